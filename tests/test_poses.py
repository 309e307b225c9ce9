"""runtime/poses.py (pose files -> Cameras, path generators) and runtime/pose_stats.py."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from helpers.datasets import SHARED_DATA
from helpers.pose_documents import (
    blender_doc,
    camera_path_doc,
    known_cameras,
    llff_array,
    nerfstudio_doc,
    ours_list,
    ours_single,
    random_documents,
)
from helpers.poses import rotation
from nerdf.runtime.camera_paths import focus_depth_from_bounds, orbit_path, spiral_path
from nerdf.runtime.cameras import Camera, look_at, rays_for_pixels
from nerdf.runtime.pose_stats import (
    RISK_3DB,
    RISK_INSIDE,
    RISK_LEVELS,
    PoseDistributionError,
    look_at_centre,
    pose_distribution,
    pose_risk,
    pose_risk_terms,
    risk_level,
)
from nerdf.runtime.poses import (
    PoseError,
    camera_to_json,
    detect_format,
    load_poses,
    parse_camera_dict,
    write_camera_path,
)

# --------------------------------------------------------------------------- fixtures / writers


def shared(cams) -> list[Camera]:
    """The same poses, all with the first camera's intrinsics (one camera model per file)."""
    c0 = cams[0]
    return [Camera(c.c2w, c0.fx, c0.fy, c0.cx, c0.cy, c0.width, c0.height, c.name) for c in cams]


def assert_same(cams, ref, rel=0.0):
    assert len(cams) == len(ref)
    for a, b in zip(cams, ref):
        assert isinstance(a, Camera)
        np.testing.assert_allclose(a.c2w, b.c2w, atol=1e-6)
        assert (a.width, a.height) == (b.width, b.height)
        for key in ("fx", "fy", "cx", "cy"):
            if rel == 0.0:
                assert getattr(a, key) == getattr(b, key), key
            else:
                assert getattr(a, key) == pytest.approx(getattr(b, key), rel=rel), key


def dump(path: Path, doc) -> Path:
    path.write_text(json.dumps(doc))
    return path


# --------------------------------------------------------------------------- our schema defaults


DEFAULT = Camera(np.eye(4), 400.0, 420.0, 210.0, 150.0, 400, 300, "default")


# --------------------------------------------------------------------------- bad input


def _c2w_list(cams):
    return cams[0].c2w.tolist()


BAD_JSON_CASES = [
    # (file name, document builder, expected message fragments after the file name)
    ("camera_path.json", lambda c: _mut(camera_path_doc(c), ("camera_path", 3, "camera_to_world"),
                                        lambda v: v[:15]),
     "frame 3: camera_to_world must have 16 numbers", ),
    ("camera_path.json", lambda c: _mut(camera_path_doc(c), ("camera_path", 1, "fov"), lambda v: 0),
     "frame 1: fov must be in (0, 180)"),
    ("camera_path.json", lambda c: _mut(camera_path_doc(c), ("camera_path", 2, "fov"),
                                        lambda v: -10.0), "frame 2: fov must be"),
    ("camera_path.json", lambda c: _mut(camera_path_doc(c), ("camera_path",), lambda v: []),
     "camera_path is empty"),
    ("camera_path.json", lambda c: _mut(camera_path_doc(c), ("render_width",), lambda v: 100000),
     "render_width 100000 exceeds"),
    ("camera_path.json", lambda c: _mut(camera_path_doc(c), ("camera_type",), lambda v: "fisheye"),
     "camera_type 'fisheye'"),
    ("camera_path.json", lambda c: _mut(camera_path_doc(c), ("camera_path", 0, "camera_to_world", 5),
                                        lambda v: "x"), "frame 0: camera_to_world[5] must be a number"),
    ("camera_path.json", lambda c: _mut(camera_path_doc(c), ("camera_path", 3), lambda v: None),
     "frame 3: frame must be a JSON object"),
    ("transforms.json", lambda c: _mut(blender_doc(c), ("frames", 2, "transform_matrix", 0, 0),
                                       lambda v: v * 3), "frame 2: transform_matrix rotation is not "
                                                         "orthonormal"),
    ("transforms.json", lambda c: _mut(blender_doc(c), ("frames", 1, "transform_matrix", 3, 0),
                                       lambda v: 0.5), "frame 1: transform_matrix bottom row"),
    ("transforms.json", lambda c: _mut(blender_doc(c), ("frames", 0, "transform_matrix", 2),
                                       lambda v: v[:3]), "frame 0: transform_matrix row 2 must have 4"),
    ("transforms.json", lambda c: _mut(blender_doc(c), ("camera_angle_x",), lambda v: 0.0),
     "frame 0: camera_angle_x must be in (0, 3.14159"),
    ("transforms.json", lambda c: _mut(blender_doc(c), ("frames",), lambda v: []), "frames is empty"),
    ("transforms.json", lambda c: _mut(blender_doc(c), ("frames", 3), lambda v: {"file_path": "x"}),
     "frame 3: transform_matrix is missing"),
    ("transforms.json", lambda c: _mut(blender_doc(c), ("w",), lambda v: 0), "frame 0: w must be positive"),
    ("transforms.json", lambda c: _mut(blender_doc(c), ("h",), lambda v: 480.5),
     "frame 0: h must be an integer"),
    ("transforms.json", lambda c: _mut(blender_doc(c), ("w",), lambda v: 10000) | {"h": 10000},
     "pixels per frame"),
    ("transforms.json", lambda c: _del(blender_doc(c), "camera_angle_x"),
     "frame 0: no intrinsics: needs fl_x/fl_y or camera_angle_x"),
    ("transforms.json", lambda c: _mut(nerfstudio_doc(c), ("fl_x",), lambda v: -1.0),
     "frame 0: fl_x must be positive"),
    ("transforms.json", lambda c: _mut(nerfstudio_doc(c, True), ("frames", 2, "fl_y"),
                                       lambda v: True), "frame 2: fl_y must be a number, got a boolean"),
    ("transforms.json", lambda c: _mut(nerfstudio_doc(c, True), ("frames", 1, "cx"),
                                       lambda v: "12"), "frame 1: cx must be a number, got a string"),
    ("transforms.json", lambda c: _del(nerfstudio_doc(c), "h"), "frame 0: h is missing"),
    ("transforms.json", lambda c: _mut(nerfstudio_doc(c), ("camera_model",),
                                       lambda v: "OPENCV_FISHEYE"), "frame 0: camera_model"),
    ("transforms.json", lambda c: _mut(nerfstudio_doc(c), ("fl_x",), lambda v: 1e-6),
     "field of view too wide"),
    ("transforms.json", lambda c: _mut(nerfstudio_doc(c), ("frames", 1, "transform_matrix", 0, 3),
                                       lambda v: 1e12), "frame 1: transform_matrix translation"),
    ("transforms.json", lambda c: _mut(nerfstudio_doc(c), ("frames",), lambda v: {"a": 1}),
     "frames must be a list, got an object"),
    ("cam.json", lambda c: _mut(ours_single(c[0]), ("width",), lambda v: 0), "width must be positive"),
    ("cam.json", lambda c: _mut(ours_single(c[0]), ("fov_y",), lambda v: 180),
     "either fx/fy or fov_y"),
    ("cam.json", lambda c: _mut(_del(ours_single(c[0]), "fx", "fy"), ("fov_y",), lambda v: 180),
     "fov_y must be in (0, 180)"),
    ("cam.json", lambda c: _mut(ours_single(c[0]), ("fy",), lambda v: 0.0), "fy must be positive"),
    ("cam.json", lambda c: _mut(ours_single(c[0]), ("camera_to_world",), lambda v: [[1, 0], [0, 1]]),
     "camera_to_world must have 4 or 3 rows"),
    ("cam.json", lambda c: _mut(ours_single(c[0]), ("camera_to_world",), lambda v: "eye"),
     "camera_to_world must be a list"),
    ("cam.json", lambda c: _mut(ours_single(c[0]), ("name",), lambda v: 3), "name must be a string"),
    ("cam.json", lambda c: _mut(ours_list(c), ("cameras", 2, "fx"), lambda v: -1),
     "frame 2: fx must be positive"),
    ("cam.json", lambda c: _mut(ours_list(c), ("cameras",), lambda v: []), "cameras is empty"),
    ("cam.json", lambda c: _mut(ours_list(c), ("extra",), lambda v: 1), "unknown field 'extra'"),
    ("cam.json", lambda c: {"intrinsics": [1, 2, 3]}, "unknown pose format"),
    ("cam.json", lambda c: [1, 2, 3], "must hold a JSON object, got a list"),
]


def _mut(doc, keys, fn):
    """Replace doc[k0][k1]... with fn(old value) (old is None when the key is new)."""
    target = doc
    for k in keys[:-1]:
        target = target[k]
    last = keys[-1]
    old = target[last] if (isinstance(target, list) or last in target) else None
    target[last] = fn(old)
    return doc


def _del(doc, *keys):
    for k in keys:
        doc.pop(k)
    return doc


# --------------------------------------------------------------------------- property test


def _check_outcome(path: Path, **kwargs) -> None:
    try:
        cams = load_poses(path, **kwargs)
    except PoseError as err:
        assert str(path) in str(err) or "override" in str(err)
        return
    assert cams and all(isinstance(c, Camera) for c in cams)
    for c in cams:
        assert np.all(np.isfinite(c.c2w)) and c.width * c.height <= 64 * 1024 * 1024
        rot = c.c2w[:3, :3]
        assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-3)
        # Corner rays are finite in float32.
        u = np.array([0.0, c.width, 0.0, c.width])
        v = np.array([0.0, 0.0, c.height, c.height])
        o, d = rays_for_pixels(c, u, v)
        assert np.all(np.isfinite(d.astype(np.float32))) and np.all(np.isfinite(o.astype(np.float32)))


# --------------------------------------------------------------------------- path generators


def forward_rig(n=25, seed=0, jitter=0.15) -> list[Camera]:
    """A forward-facing grid: cameras on the plane z = 0 looking down -z, orientations jittered."""
    rng = np.random.default_rng(seed)
    cams = []
    for x in np.linspace(-1, 1, 5):
        for y in np.linspace(-0.6, 0.6, 5):
            c2w = np.eye(4)
            c2w[:3, :3] = rotation(rng.normal(size=3), rng.uniform(0, jitter))
            c2w[:3, 3] = [x, y, rng.normal(scale=0.05)]
            cams.append(Camera(c2w, 400.0, 400.0, 252.0, 189.0, 504, 378))
    return cams[:n]


def orbit_rig(n=40, radius=4.0, seed=0) -> list[Camera]:
    """Cameras on the upper hemisphere around the origin, world up +z, looking at the origin."""
    rng = np.random.default_rng(seed)
    cams = []
    for _ in range(n):
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(0.2, 1.2)
        eye = radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        cams.append(Camera(look_at(eye, np.zeros(3), np.array([0, 0, 1.0])), 300.0, 300.0,
                           200.0, 200.0, 400, 400))
    return cams


def c2ws(cams) -> np.ndarray:
    return np.stack([c.c2w for c in cams])


# --------------------------------------------------------------------------- the tests, a class per behaviour


class TestRoundTrips:
    """Every format reads back the cameras written to it."""

    def test_ours_single_round_trip(self, tmp_path):
        cam = known_cameras(1, plain=False)[0]
        out = load_poses(dump(tmp_path / "cam.json", ours_single(cam)))
        assert_same(out, [cam])
        assert out[0].name == "c0"

    def test_ours_list_round_trip(self, tmp_path):
        cams = known_cameras(5, plain=False)
        assert_same(load_poses(dump(tmp_path / "path.json", ours_list(cams))), cams)

    def test_ours_accepts_flat_and_3x4(self, tmp_path):
        cam = known_cameras(1)[0]
        for c2w in (cam.c2w.reshape(-1).tolist(), cam.c2w[:3].tolist(), cam.c2w[:3].reshape(-1).tolist()):
            doc = {**camera_to_json(cam), "camera_to_world": c2w}
            assert_same(load_poses(dump(tmp_path / "c.json", doc)), [cam])

    def test_blender_round_trip(self, tmp_path):
        cams = known_cameras(3, width=200, height=200)
        cams = [Camera(c.c2w, 250.0, 250.0, 100.0, 100.0, 200, 200) for c in cams]
        out = load_poses(dump(tmp_path / "transforms_train.json", blender_doc(cams)))
        assert_same(out, cams, rel=1e-12)
        assert out[1].name == "./train/r_1"

    def test_blender_default_size(self, tmp_path):
        cams = [Camera(c.c2w, 1000.0, 1000.0, 400.0, 400.0, 800, 800) for c in known_cameras(2)]
        doc = blender_doc(cams, with_size=False)
        assert_same(load_poses(dump(tmp_path / "transforms.json", doc)), cams, rel=1e-12)
        # With an override the fov-based intrinsics are built at that size (square pixels).
        out = load_poses(tmp_path / "transforms.json", width=400, height=300)
        assert (out[0].width, out[0].height) == (400, 300)
        assert out[0].fx == pytest.approx(500.0) and out[0].fy == out[0].fx
        # A default camera supplies the size when neither the file nor an override does.
        out = load_poses(tmp_path / "transforms.json", default_camera=camera_to_json(
            Camera(np.eye(4), 10.0, 10.0, 5.0, 5.0, 400, 400)))
        assert (out[0].width, out[0].fx) == (400, pytest.approx(500.0))

    @pytest.mark.parametrize("per_frame", [False, True])
    def test_nerfstudio_transforms_round_trip(self, tmp_path, per_frame):
        cams = known_cameras(4, plain=False)
        if per_frame:  # per-frame intrinsics may differ between frames
            cams = [Camera(c.c2w, c.fx + i, c.fy + 2 * i, c.cx - i, c.cy + i, c.width, c.height)
                    for i, c in enumerate(cams)]
        else:
            cams = shared(cams)
        out = load_poses(dump(tmp_path / "transforms.json", nerfstudio_doc(cams, per_frame)))
        assert_same(out, cams)

    def test_nerfstudio_frame_value_beats_top_level(self, tmp_path):
        cams = shared(known_cameras(2, plain=False))
        doc = nerfstudio_doc(cams)
        doc["frames"][1]["fl_x"] = 999.0
        out = load_poses(dump(tmp_path / "transforms.json", doc))
        assert out[0].fx == cams[0].fx and out[1].fx == 999.0 and out[1].fy == cams[0].fy

    @pytest.mark.parametrize("lens", [{"k1": 0.01}, {"p2": -0.002}, {"is_fisheye": True},
                                      {"camera_model": "OPENCV_FISHEYE"}])
    def test_renderer_refuses_distortion_and_fisheye_unless_told(self, tmp_path, lens):
        """A capture camera with a lens the pinhole renderer cannot honour is refused (naming the
        frame, the lens and the flag), never silently rendered as a pinhole; lens="pinhole" renders
        its pinhole part on request."""
        cams = shared(known_cameras(3, plain=False))
        path = dump(tmp_path / "transforms.json", {**nerfstudio_doc(cams), **lens})
        with pytest.raises(PoseError, match=r"transforms\.json: frame 0: .*--ignore-distortion"):
            load_poses(path)
        assert_same(load_poses(path, lens="pinhole"), cams)

    def test_camera_path_round_trip(self, tmp_path):
        cams = known_cameras(6)
        out = load_poses(dump(tmp_path / "camera_path.json", camera_path_doc(cams)))
        assert_same(out, cams, rel=1e-12)

    def test_write_camera_path_round_trip(self, tmp_path):
        cams = known_cameras(6)
        write_camera_path(tmp_path / "camera_path.json", cams, fps=24)
        doc = json.loads((tmp_path / "camera_path.json").read_text())
        assert doc["render_width"] == 320 and doc["seconds"] == pytest.approx(6 / 24)
        assert all(len(f["camera_to_world"]) == 16 and "nerdf_intrinsics" not in f
                   for f in doc["camera_path"])
        assert_same(load_poses(tmp_path / "camera_path.json"), cams, rel=1e-12)

    def test_write_camera_path_keeps_non_plain_intrinsics(self, tmp_path):
        cams = known_cameras(3, plain=False)
        write_camera_path(tmp_path / "camera_path.json", cams)
        assert_same(load_poses(tmp_path / "camera_path.json"), cams)

    def test_write_camera_path_rejects_mixed_sizes(self, tmp_path):
        cams = known_cameras(2) + known_cameras(1, width=100, height=100)
        with pytest.raises(PoseError, match="frame 2: size"):
            write_camera_path(tmp_path / "p.json", cams)
        with pytest.raises(PoseError, match="no cameras"):
            write_camera_path(tmp_path / "p.json", [])

    def test_llff_round_trip(self, tmp_path):
        cams = known_cameras(5, width=504, height=378)
        np.save(tmp_path / "poses_bounds.npy", llff_array(cams))
        out = load_poses(tmp_path / "poses_bounds.npy")
        assert_same(out, cams)
        assert out[2].name == "002"

    def test_format_detected_by_content_not_name(self, tmp_path):
        cams = known_cameras(2, width=504, height=378)
        np.save(tmp_path / "poses.npy", llff_array(cams))
        (tmp_path / "poses.npy").rename(tmp_path / "strange.json")
        assert_same(load_poses(tmp_path / "strange.json"), cams)
        assert detect_format(camera_path_doc(cams)) == "nerfstudio camera_path"
        assert detect_format(blender_doc(cams)) == "blender transforms"
        assert detect_format(nerfstudio_doc(cams)) == "nerfstudio transforms"
        assert detect_format(ours_list(cams)) == "nerdf camera list"
        assert detect_format(ours_single(cams[0])) == "nerdf camera json"


class TestSizeAndFrame:
    """Render-size overrides and the world_from_file similarity."""

    @pytest.mark.parametrize("fmt", ["ours", "blender", "nerfstudio", "camera_path", "llff"])
    def test_width_height_override(self, tmp_path, fmt):
        cams = shared(known_cameras(3, width=640, height=480))
        path = tmp_path / "poses"
        if fmt == "llff":
            path = tmp_path / "poses_bounds.npy"
            np.save(path, llff_array(cams))
        else:
            doc = {"ours": ours_list, "blender": blender_doc, "nerfstudio": nerfstudio_doc,
                   "camera_path": camera_path_doc}[fmt](cams)
            dump(path, doc)
        for w, h in ((320, 240), (320, None), (None, 240)):
            out = load_poses(path, width=w, height=h)
            want = [c.resized(320, 240) for c in cams]
            assert_same(out, want, rel=1e-12)
        # A different aspect ratio scales x and y independently (Camera.resized).
        out = load_poses(path, width=100, height=100)
        assert_same(out, [c.resized(100, 100) for c in cams], rel=1e-12)

    def test_override_limits(self, tmp_path):
        path = dump(tmp_path / "cam.json", ours_single(known_cameras(1)[0]))
        for bad in (0, -1, 1.5, 20000, "640", True):
            with pytest.raises(PoseError, match="width override"):
                load_poses(path, width=bad)
        with pytest.raises(PoseError, match="pixels per frame"):
            load_poses(path, width=16384, height=16384)

    def test_world_from_file_similarity(self, tmp_path):
        cams = known_cameras(4, width=504, height=378)
        np.save(tmp_path / "poses_bounds.npy", llff_array(cams))
        m = np.eye(4)
        scale = 0.25
        m[:3, :3] = scale * rotation([1, 2, 3], 0.4)
        m[:3, 3] = [1.0, -2.0, 0.5]
        out = load_poses(tmp_path / "poses_bounds.npy", world_from_file=m)
        for a, b in zip(out, cams):
            np.testing.assert_allclose(a.c2w[:3, 3], m[:3, :3] @ b.c2w[:3, 3] + m[:3, 3], atol=1e-12)
            np.testing.assert_allclose(a.c2w[:3, :3], rotation([1, 2, 3], 0.4) @ b.c2w[:3, :3], atol=1e-12)
            # The same pixel sees the same world point direction after the change of frame.
            _, d_file = rays_for_pixels(b, np.array(10.0), np.array(20.0))
            _, d_world = rays_for_pixels(a, np.array(10.0), np.array(20.0))
            np.testing.assert_allclose(d_world, rotation([1, 2, 3], 0.4) @ d_file, atol=1e-12)
        shear = np.eye(4)
        shear[0, 1] = 0.5
        for bad, field in ((shear, "rotation, uniform scale"), (np.diag([1, 1, -1, 1.0]), "handedness"),
                           (np.eye(3), "4x4"), (np.full((4, 4), np.nan), "non-finite")):
            with pytest.raises(PoseError, match=field):
                load_poses(tmp_path / "poses_bounds.npy", world_from_file=bad)


class TestOurSchemaDefaults:
    """Our camera JSON: what the default camera fills in."""

    def test_default_camera_fills_everything(self):
        cam = parse_camera_dict({}, camera_to_json(DEFAULT))
        assert_same([cam], [DEFAULT])

    def test_default_camera_fills_intrinsics_scaled(self):
        c2w = known_cameras(1)[0].c2w
        cam = parse_camera_dict({"camera_to_world": c2w.tolist(), "width": 800},
                                camera_to_json(DEFAULT))
        assert_same([cam], [Camera(c2w, 800.0, 840.0, 420.0, 300.0, 800, 600)])

    def test_default_camera_single_focal_and_fov(self):
        cam = parse_camera_dict({"fx": 200.0}, camera_to_json(DEFAULT))
        assert cam.fy == pytest.approx(210.0)  # keeps the default's pixel aspect
        assert (cam.cx, cam.cy) == (210.0, 150.0)
        cam = parse_camera_dict({"fov_y": 90.0}, camera_to_json(DEFAULT))
        assert cam.fy == pytest.approx(150.0) and cam.fx == pytest.approx(150.0 * 400 / 420)
        cam = parse_camera_dict({"camera_to_world": np.eye(4).tolist(), "fov_y": 90.0,
                                 "width": 64, "height": 32})
        assert (cam.fx, cam.fy, cam.cx, cam.cy) == (pytest.approx(16.0), pytest.approx(16.0), 32.0, 16.0)

    def test_default_camera_without_pose(self):
        default = {k: v for k, v in camera_to_json(DEFAULT).items() if k != "camera_to_world"}
        cam = parse_camera_dict({"camera_to_world": np.eye(4).tolist()}, default)
        assert cam.fx == 400.0
        with pytest.raises(PoseError, match="camera_to_world is required"):
            parse_camera_dict({"width": 10, "height": 10}, default)

    def test_parse_camera_dict_errors_name_where_and_field(self):
        body = {"camera_to_world": np.eye(4).tolist(), "fx": -5, "width": 10, "height": 10}
        with pytest.raises(PoseError, match=r"^request body: fx must be positive"):
            parse_camera_dict(body, where="request body")
        with pytest.raises(PoseError, match="unknown field 'fov'"):
            parse_camera_dict({**body, "fx": 5, "fov": 40}, where="request body")
        assert parse_camera_dict({**body, "fx": 5, "format": "png"}, allow_extra={"format"}).fx == 5
        with pytest.raises(PoseError, match="either fx/fy or fov_y"):
            parse_camera_dict({**body, "fx": 5, "fov_y": 40})
        with pytest.raises(PoseError, match="width is required"):
            parse_camera_dict({"camera_to_world": np.eye(4).tolist(), "fx": 5, "height": 10})
        with pytest.raises(PoseError, match="needs fx/fy or fov_y"):
            parse_camera_dict({"camera_to_world": np.eye(4).tolist(), "width": 5, "height": 10})
        with pytest.raises(PoseError, match="default_camera: fx must be positive"):
            parse_camera_dict({}, {**camera_to_json(DEFAULT), "fx": 0})
        with pytest.raises(PoseError, match="camera must be a JSON object"):
            parse_camera_dict([1, 2, 3])


class TestBadInput:
    """Bad input: PoseError naming file, frame and field."""

    @pytest.mark.parametrize("name,build,fragment", BAD_JSON_CASES,
                             ids=[f"{i}-{c[2][:40]}" for i, c in enumerate(BAD_JSON_CASES)])
    def test_bad_json_raises_pose_error_naming_file_frame_field(self, tmp_path, name, build, fragment):
        path = dump(tmp_path / name, build(known_cameras(4)))
        with pytest.raises(PoseError) as info:
            load_poses(path)
        msg = str(info.value)
        assert msg.startswith(str(path) + ": "), msg
        assert fragment in msg, msg

    @pytest.mark.parametrize("text,fragment", [
        ("{", "malformed JSON"),
        ('{"camera_path": [}', "malformed JSON"),
        ("", "malformed JSON"),
        ("[" * 100000, "malformed JSON"),
        ('{"fx": NaN, "fy": 1, "width": 2, "height": 2, "camera_to_world": []}', "fx must be finite"),
        ('{"fx": 1e400, "width": 2, "height": 2, "camera_to_world": []}', "fx must be finite"),
        ('{"fx": ' + "9" * 400 + ', "width": 2, "height": 2}', "fx is too large"),
        ('{"fx": 1, "width": ' + "9" * 400 + ', "height": 2}', "width is too large"),
    ])
    def test_malformed_text(self, tmp_path, text, fragment):
        path = tmp_path / "bad.json"
        path.write_text(text)
        with pytest.raises(PoseError, match=r"bad\.json: .*" + re.escape(fragment)):
            load_poses(path)

    def test_binary_missing_and_bad_npy(self, tmp_path):
        (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00garbage")
        with pytest.raises(PoseError, match="bin.json: not UTF-8"):
            load_poses(tmp_path / "bin.json")
        with pytest.raises(PoseError, match="missing.json: cannot read"):
            load_poses(tmp_path / "missing.json")
        with pytest.raises(PoseError, match="cannot read"):
            load_poses(tmp_path)  # a directory
        cams = known_cameras(3, width=504, height=378)
        good = llff_array(cams)
        cases = [
            (np.zeros((3, 15)), "shape (N, 17)"),
            (np.zeros((0, 17)), "no poses"),
            (np.array(["a", "b"]), "numeric array"),
        ]
        bad_pose = good.copy()
        bad_pose[1, 0] = np.nan
        cases.append((bad_pose, "frame 1: pose has non-finite"))
        bad_rot = good.copy()
        bad_rot[2, :3] *= 2
        cases.append((bad_rot, "frame 2: pose rotation is not orthonormal"))
        bad_focal = good.copy()
        bad_focal[0, 14] = -1
        cases.append((bad_focal, "frame 0: hwf focal must be positive"))
        bad_h = good.copy()
        bad_h[1, 4] = 378.4
        cases.append((bad_h, "frame 1: hwf height must be an integer"))
        bad_bounds = good.copy()
        bad_bounds[2, 16] = np.inf
        cases.append((bad_bounds, "frame 2: bounds have non-finite"))
        for arr, fragment in cases:
            np.save(tmp_path / "poses_bounds.npy", arr)
            with pytest.raises(PoseError, match=r"poses_bounds\.npy: .*" + re.escape(fragment)):
                load_poses(tmp_path / "poses_bounds.npy")
        (tmp_path / "trunc.npy").write_bytes((tmp_path / "poses_bounds.npy").read_bytes()[:60])
        with pytest.raises(PoseError, match="trunc.npy: not a readable .npy"):
            load_poses(tmp_path / "trunc.npy")
        np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
        with pytest.raises(PoseError, match="obj.npy"):
            load_poses(tmp_path / "obj.npy")


class TestRandomDocuments:
    """Property: any document gives cameras or a PoseError, nothing else."""

    @settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                      HealthCheck.too_slow])
    @given(doc=random_documents, size=st.sampled_from([(None, None), (64, None), (33, 17)]))
    def test_random_json_documents_give_cameras_or_pose_error(self, tmp_path, doc, size):
        path = tmp_path / "random.json"
        path.write_text(json.dumps(doc, allow_nan=True))
        _check_outcome(path, width=size[0], height=size[1])

    @settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(rows=st.integers(0, 4), cols=st.sampled_from([17, 17, 17, 15]),
           data=st.data())
    def test_random_npy_gives_cameras_or_pose_error(self, tmp_path, rows, cols, data):
        base = llff_array(known_cameras(max(rows, 1), width=504, height=378))[:rows]
        arr = np.zeros((rows, cols))
        arr[:, :min(cols, 17)] = base[:, :cols]
        for _ in range(data.draw(st.integers(0, 3))):
            if rows:
                i, j = data.draw(st.integers(0, rows - 1)), data.draw(st.integers(0, cols - 1))
                arr[i, j] = data.draw(st.floats(allow_nan=True, allow_infinity=True, width=64))
        np.save(tmp_path / "poses_bounds.npy", arr)
        _check_outcome(tmp_path / "poses_bounds.npy")


class TestPathGenerators:
    """Spiral and orbit camera paths, look_at."""

    def test_spiral_path_shape_and_distribution(self):
        cams = forward_rig()
        path = spiral_path(cams, 40, focus_depth=10.0)
        assert len(path) == 40 and all(isinstance(c, Camera) for c in path)
        assert (path[0].fx, path[0].width) == (cams[0].fx, cams[0].width)
        dist = pose_distribution(c2ws(cams), "forward")
        assert max(pose_risk(dist, c.c2w) for c in path) < 1.2
        focus = np.array([0.0, 0.0, -10.0])
        for c in path:  # every frame looks at the focus point
            axis = -c.c2w[:3, 2]
            to_focus = focus - c.c2w[:3, 3]
            assert np.degrees(np.arccos(axis @ to_focus / np.linalg.norm(to_focus))) < 1.0
        with pytest.raises(PoseError, match="focus_depth"):
            spiral_path(cams, 10, focus_depth=0.0)
        with pytest.raises(PoseError, match="n_frames"):
            spiral_path(cams, 0, focus_depth=1.0)
        assert focus_depth_from_bounds(2.0, 2.0) == pytest.approx(2.0)
        assert 2.0 < focus_depth_from_bounds(2.0, 100.0) < 100.0

    def test_orbit_path_shape_and_distribution(self):
        cams = orbit_rig()
        path = orbit_path(cams, 36)
        assert len(path) == 36
        dist = pose_distribution(c2ws(cams), "orbit")
        np.testing.assert_allclose(dist["center"], 0.0, atol=1e-9)
        assert dist["radius_mean"] == pytest.approx(4.0)
        assert max(pose_risk(dist, c.c2w) for c in path) < 1.0
        for c in path:
            assert np.linalg.norm(c.c2w[:3, 3]) == pytest.approx(4.0)
            np.testing.assert_allclose(-c.c2w[:3, 2], -c.c2w[:3, 3] / 4.0, atol=1e-9)  # faces the centre
        np.testing.assert_allclose(look_at_centre(c2ws(path)), 0.0, atol=1e-9)
        with pytest.raises(PoseError, match="parallel"):
            orbit_path(forward_rig(jitter=0.0), 10)

    def test_look_at_orientation(self):
        c2w = look_at(np.array([0, -5.0, 0]), np.zeros(3), np.array([0, 0, 1.0]))
        np.testing.assert_allclose(-c2w[:3, 2], [0, 1, 0], atol=1e-12)   # looks at the target
        np.testing.assert_allclose(c2w[:3, 1], [0, 0, 1], atol=1e-12)    # y is up
        np.testing.assert_allclose(np.linalg.det(c2w[:3, :3]), 1.0)
        with pytest.raises(PoseError, match="parallel"):
            look_at(np.array([0, 0, 5.0]), np.zeros(3), np.array([0, 0, 1.0]))


class TestPoseStatistics:
    """Pose risk against the training poses."""

    @pytest.mark.parametrize("rig,make", [("forward", forward_rig), ("orbit", orbit_rig)])
    def test_training_poses_score_at_most_one(self, rig, make):
        cams = make()
        dist = pose_distribution(c2ws(cams), rig)
        json.dumps(dist, allow_nan=False)           # plain JSON
        risks = [pose_risk(dist, c.c2w) for c in cams]
        assert max(risks) == pytest.approx(1.0) and min(risks) >= 0.0
        assert pose_distribution(c2ws(cams), rig) == dist  # deterministic
        assert pose_distribution(c2ws(cams)[::-1], rig)["position_mean"] == pytest.approx(dist["position_mean"])
        # The poses themselves are kept (subsampled past max_poses) for path generation.
        np.testing.assert_array_equal(np.array(dist["c2ws"]), c2ws(cams))
        few = pose_distribution(c2ws(cams), rig, max_poses=5)["c2ws"]
        assert len(few) == 5 and few[0] == cams[0].c2w.tolist() and few[-1] == cams[-1].c2w.tolist()

    def test_forward_risk_zero_at_mean_and_monotone_along_axes(self):
        cams = forward_rig()
        dist = pose_distribution(c2ws(cams), "forward")
        mean = np.eye(4)
        mean[:3, :3] = look_at(np.zeros(3), np.array(dist["view_axis_mean"]), np.array([0, 1.0, 0]))[:3, :3]
        mean[:3, 3] = dist["position_mean"]
        assert pose_risk(dist, mean) == pytest.approx(0.0, abs=1e-9)
        for axis in np.eye(3):
            risks = []
            for step in np.linspace(0, 20, 41):
                c2w = mean.copy()
                c2w[:3, 3] = mean[:3, 3] + step * axis
                risks.append(pose_risk(dist, c2w))
            assert np.all(np.diff(risks) > 0), axis
            assert risks[-1] > 3
        # Turning the camera away also grows the risk monotonically.
        turned = [pose_risk(dist, np.block([[rotation([0, 1, 0], a) @ mean[:3, :3], mean[:3, 3:]],
                                            [np.zeros((1, 3)), np.ones((1, 1))]]))
                  for a in np.radians(np.linspace(0, 90, 19))]
        assert np.all(np.diff(turned) > 0) and turned[-1] > 5

    def test_risk_levels_follow_the_calibrated_thresholds(self):
        assert risk_level(0.0) == risk_level(RISK_INSIDE) == "inside"
        assert risk_level(np.nextafter(RISK_INSIDE, 2.0)) == "outside"
        assert risk_level(np.nextafter(RISK_3DB, 0.0)) == "outside"
        assert risk_level(RISK_3DB) == risk_level(1e300) == risk_level(float("nan")) == "far"
        assert RISK_LEVELS == ("inside", "outside", "far") and RISK_INSIDE < RISK_3DB

    def test_orbit_risk_terms(self):
        cams = orbit_rig()
        dist = pose_distribution(c2ws(cams), "orbit")
        up = np.array([0, 0, 1.0])
        eye = 4.0 * np.array([np.cos(0.7), 0.0, np.sin(0.7)])
        assert pose_risk(dist, look_at(eye, np.zeros(3), up)) < 1.0
        # Moving in or out along the radius grows the risk; so does dropping below the horizon.
        radial = [pose_risk(dist, look_at(eye * s, np.zeros(3), up)) for s in (1.0, 1.5, 2.0, 3.0)]
        assert np.all(np.diff(radial) > 0) and radial[-1] > 3
        closer = [pose_risk(dist, look_at(eye * s, np.zeros(3), up)) for s in (1.0, 0.8, 0.5, 0.2)]
        assert np.all(np.diff(closer) > 0)
        below = 4.0 * np.array([np.cos(-1.0), 0.0, np.sin(-1.0)])
        assert pose_risk_terms(dist, look_at(below, np.zeros(3), up))["elevation"] > 1.0
        # Looking away from the centre.
        away = look_at(eye, eye + (eye - 0), up)
        assert pose_risk_terms(dist, away)["look"] > 10

    def test_orbit_partial_azimuth(self):
        # Cameras on a half circle only: the other side is out of distribution.
        cams = [Camera(look_at(4 * np.array([np.cos(a), np.sin(a), 1.0]), np.zeros(3),
                               np.array([0, 0, 1.0])), 300.0, 300.0, 200.0, 200.0, 400, 400)
                for a in np.linspace(0, np.pi, 12)]
        dist = pose_distribution(c2ws(cams), "orbit")
        assert not dist["azimuth_full"] and dist["azimuth_halfwidth_deg"] == pytest.approx(90.0)
        risks = [pose_risk_terms(dist, look_at(4 * np.array([np.cos(a), np.sin(a), 1.0]), np.zeros(3),
                                               np.array([0, 0, 1.0])))["azimuth"]
                 for a in np.radians([90, 135, 180, 225, 270])]
        assert risks[0] == pytest.approx(0.0, abs=1e-9) and risks[2] == pytest.approx(1.0)
        assert np.all(np.diff(risks) > 0)

    def test_pose_stats_errors(self):
        with pytest.raises(PoseDistributionError, match="rig"):
            pose_distribution(c2ws(forward_rig()), "spherical")
        with pytest.raises(PoseDistributionError, match="shape"):
            pose_distribution(np.zeros((3, 3, 3)), "forward")
        with pytest.raises(PoseDistributionError, match="non-finite"):
            pose_distribution(np.full((2, 4, 4), np.nan), "forward")
        # An orbit with no common centre falls back to forward statistics (and says so).
        flat = pose_distribution(c2ws(forward_rig(jitter=0.0)), "orbit")
        assert flat["rig"] == "forward" and "parallel" in flat["rig_fallback"]
        assert pose_risk(flat, forward_rig(jitter=0.0)[3].c2w) <= 1.0
        dist = pose_distribution(c2ws(forward_rig()), "forward")
        with pytest.raises(PoseDistributionError, match="position_scale is missing"):
            pose_risk({k: v for k, v in dist.items() if k != "position_scale"}, np.eye(4))
        with pytest.raises(PoseDistributionError, match="version"):
            pose_risk({**dist, "version": 99}, np.eye(4))
        with pytest.raises(PoseDistributionError, match="position_mean must have shape"):
            pose_risk({**dist, "position_mean": [1, 2]}, np.eye(4))
        # A single camera: itself is risk 0, any move is far outside.
        one = pose_distribution(c2ws(forward_rig())[:1], "forward")
        assert pose_risk(one, forward_rig()[0].c2w) == pytest.approx(0.0)
        assert pose_risk(one, forward_rig()[1].c2w) > 100


class TestRealData:
    """The development datasets (skipped when absent)."""

    @pytest.mark.skipif(not (SHARED_DATA / "llff_horns" / "poses_bounds.npy").exists(),
                        reason="shared/data/llff_horns absent")
    def test_real_llff_horns(self):
        cams = load_poses(SHARED_DATA / "llff_horns" / "poses_bounds.npy", width=504)
        assert len(cams) == 62 and (cams[0].width, cams[0].height) == (504, 378)
        assert cams[0].fx == pytest.approx(421.103, abs=1e-3)
        dist = pose_distribution(c2ws(cams), "forward")
        assert dist["view_angle_max_deg"] == pytest.approx(14.1, abs=0.1)
        path = spiral_path(cams, 60, focus_depth=focus_depth_from_bounds(11.17, 168.95))
        assert max(pose_risk(dist, c.c2w) for c in path) < 1.2

    @pytest.mark.skipif(not (SHARED_DATA / "blender_lego_400" / "transforms_train.json").exists(),
                        reason="shared/data/blender_lego_400 absent")
    def test_real_blender_lego(self):
        train = load_poses(SHARED_DATA / "blender_lego_400" / "transforms_train.json", width=400, height=400)
        test = load_poses(SHARED_DATA / "blender_lego_400" / "transforms_test.json", width=400, height=400)
        assert len(train) == 100 and train[0].fx == pytest.approx(555.555, abs=1e-2)
        dist = pose_distribution(c2ws(train), "orbit")
        assert max(pose_risk(dist, c.c2w) for c in test) < 1.0
        assert max(pose_risk(dist, c.c2w) for c in orbit_path(train, 24)) < 1.0
