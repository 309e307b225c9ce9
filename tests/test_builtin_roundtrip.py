"""Every built-in rig round-trips: generate -> load with the real loader -> the same poses (1e-6)
and images (1/255), and the analytic teacher seen through the loader's frame reproduces them."""

import numpy as np
import pytest
import torch

from helpers.builtin_scenes import TINY
from nerdf.runtime.cameras import Camera, camera_rays
from nerdf.runtime.metrics import psnr
from nerdf.train import builtin, scene_field, scene_rigs
from nerdf.train.datasets import load_dataset
from nerdf.train.evaluation import render_camera


@pytest.fixture(params=["forward", "orbit"])
def rig_dataset(request, scene_cache):
    rig = request.param
    folder = builtin.builtin_dir(scene_cache, rig, TINY["n_views"], TINY["width"], TINY["height"],
                                 TINY["seed"])
    return rig, load_dataset(folder)


def generated_cameras(rig):
    make = scene_rigs.forward_rig if rig == "forward" else scene_rigs.orbit_rig
    return make(TINY["n_views"], TINY["width"], TINY["height"], TINY["seed"])


def test_poses_round_trip(rig_dataset):
    rig, ds = rig_dataset
    cams = generated_cameras(rig)
    assert len(ds.cameras) == len(cams) + (0 if rig == "forward" else len(ds.split["val"]))
    file_c2w = ds.info["file_c2w"]
    for k, loaded in enumerate(ds.cameras):
        assert np.allclose(ds.file_to_loaded(file_c2w[k]), loaded.c2w, atol=1e-6)
    # every file pose is one of the generated poses (orbit's val views repeat test poses)
    gen = np.stack([c.c2w for c in cams])
    for k in range(len(file_c2w)):
        assert np.min(np.abs(gen - file_c2w[k]).reshape(len(gen), -1).max(1)) < 1e-6


def test_images_round_trip_within_one_level(rig_dataset):
    rig, ds = rig_dataset
    field = scene_field.builtin_teacher(rig, seed=TINY["seed"])
    near, far = scene_rigs.rig_bounds(rig)
    cam_file = ds.info["file_c2w"][0]
    cam = ds.cameras[0]
    gen_cam = Camera(cam_file, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
    o, d = camera_rays(gen_cam)
    gt = scene_field.render_field(field, torch.from_numpy(o), torch.from_numpy(d), near, far,
                                  TINY["n_samples"], field.background)["rgb"].numpy()
    assert np.abs(gt.reshape(ds.images[0].shape) - ds.images[0]).max() <= 1.0 / 255 + 1e-6


def test_teacher_in_loaded_frame_reproduces_the_images(rig_dataset):
    rig, ds = rig_dataset
    teacher = builtin.builtin_teacher_for(ds, rig, seed=TINY["seed"], n_samples=256)
    cams, images = ds.subset("test")
    out = render_camera(lambda o, d: teacher.render(o, d), cams[0])
    assert psnr(out["rgb"], images[0]) > 30.0
    if ds.depths is not None:
        gt = ds.depths[ds.split["test"][0]]
        rel = np.abs(out["depth"] - gt) / gt
        assert np.median(rel) < 0.02
