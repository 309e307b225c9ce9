"""``builtin:forward`` / ``builtin:orbit``: the procedural scene as a dataset plus its exact teacher.

The scene is generated once into a cache folder (keyed by rig, seed, size and view count), loaded
with the same loader users' data goes through, and paired with the analytic field, mapped into the
loader's (recentred, rescaled) frame.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from nerdf.train import scene_field, scene_rigs, scenes
from nerdf.train.datasets import Dataset, load_dataset

BUILTIN_PREFIX = "builtin:"
# Where generated scenes are kept between runs (override with NERDF_CACHE or --cache).
DEFAULT_CACHE = Path(os.environ.get("NERDF_CACHE", Path.home() / ".cache" / "nerdf" / "scenes"))


def is_builtin(spec: str) -> bool:
    return str(spec).startswith(BUILTIN_PREFIX)


def parse_builtin(spec: str) -> str:
    rig = str(spec)[len(BUILTIN_PREFIX):]
    if rig not in scene_rigs.RIGS:
        raise ValueError(f"--scene {spec!r}: expected builtin:forward or builtin:orbit")
    return rig


def builtin_dir(cache: Path, rig: str, n_views: int, width: int, height: int, seed: int) -> Path:
    return Path(cache) / f"builtin_{rig}_{n_views}v_{width}x{height}_seed{seed}"


def ensure_builtin_scene(rig: str, cache: Path, n_views: int = 30, width: int = 128,
                         height: int = 96, seed: int = 0, log=print) -> Path:
    """Generate the scene into the cache unless one of the same generator version and
    parameters is already there (a stale cache from an older field is regenerated)."""
    folder = builtin_dir(cache, rig, n_views, width, height, seed)
    marker = folder / "scene.json"
    if marker.is_file():
        try:
            info = json.loads(marker.read_text())
            if (info.get("version"), info.get("rig"), info.get("n_views"), info.get("width"),
                    info.get("height"), info.get("seed")) == (scenes.SCENE_VERSION, rig, n_views,
                                                              width, height, seed):
                return folder
        except json.JSONDecodeError:
            pass
    log(f"generating built-in {rig} scene ({n_views} views, {width}x{height}) in {folder}")
    if folder.exists() and not marker.is_file():   # debris of an older nerdf: not a scene
        shutil.rmtree(folder)
    # make_scene writes beside the folder and renames over it: all or nothing
    scenes.make_scene(folder, rig=rig, n_views=n_views, width=width, height=height, seed=seed)
    return folder


def builtin_teacher_for(dataset: Dataset, rig: str, seed: int = 0, n_samples: int = 256):
    """The analytic field as a Teacher in the dataset's loaded frame."""
    from nerdf.train.teachers import AnalyticTeacher

    field = scene_field.builtin_teacher(rig, seed=seed, background=tuple(dataset.scene.background))
    return AnalyticTeacher(field, dataset.scene, dataset.world_from_file, n_samples=n_samples)


def load_builtin(spec: str, cache: Path, n_views: int = 30, width: int = 128, height: int = 96,
                 seed: int = 0, log=print) -> tuple[Dataset, object]:
    rig = parse_builtin(spec)
    folder = ensure_builtin_scene(rig, cache, n_views, width, height, seed, log)
    dataset = load_dataset(folder)
    return dataset, builtin_teacher_for(dataset, rig, seed)
