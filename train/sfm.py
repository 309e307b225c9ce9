"""Poses for a folder of plain photos, by structure from motion, written as an LLFF dataset.

    nerdf-data sfm PHOTOS -o DATASET     (nerdf-pipeline PHOTOS runs it first)

pycolmap (COLMAP's Python bindings, the ``sfm`` extra) does the work: SIFT features on the CPU,
exhaustive matching with geometric verification, incremental mapping with bundle adjustment, all
photos sharing one camera. For a lens model with distortion (SIMPLE_RADIAL, COLMAP's default for
unknown photos) COLMAP's own undistorter then writes pinhole images; for SIMPLE_PINHOLE the
photos are used as they are.

The result is an LLFF dataset, the layout the loaders read best for both forward-facing and 360
captures: ``images/`` (the registered photos, pinhole) and ``poses_bounds.npy`` (each pose in
LLFF's [down, right, back] columns with hwf, and the view's near/far depth bounds: the 0.5 and
99.5 percentiles of the depths of the 3D points the view sees, as LLFF's imgs2poses does), plus
``sfm.json`` (what was registered, the reprojection error, the times).
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from nerdf.runtime.capture_files import llff_row
from nerdf.runtime.files import build_folder

PHOTO_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
CAMERA_MODELS = ("SIMPLE_RADIAL", "SIMPLE_PINHOLE", "PINHOLE", "RADIAL", "OPENCV")
PINHOLE = ("SIMPLE_PINHOLE", "PINHOLE")
MIN_PHOTOS = 3
BOUNDS_PERCENTILES = (0.5, 99.5)
MIN_POINTS_PER_VIEW = 5  # fewer visible 3D points: the view's bounds come from all points


class SfmError(ValueError):
    """Structure from motion could not pose the photos; the message says what to try."""


def list_photos(folder: Path) -> list[Path]:
    """The photos directly inside ``folder`` (sorted by name)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir()
                  if p.is_file() and not p.name.startswith(".")
                  and p.suffix.lower() in PHOTO_EXTENSIONS)


def _pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise SfmError("structure from motion needs pycolmap: pip install 'nerdf[sfm]' (or "
                       "pip install pycolmap), or pose the photos with COLMAP yourself and "
                       "pass the dataset") from None
    pycolmap.logging.minloglevel = 2  # errors only: COLMAP's info and solver warnings are long
    return pycolmap


def c2w_opengl(cam_from_world) -> np.ndarray:
    """COLMAP's world-to-camera (OpenCV axes: x right, y down, z forward) -> OpenGL c2w [4, 4]."""
    w2c = np.eye(4)
    w2c[:3, :4] = np.asarray(cam_from_world.matrix(), np.float64)
    c2w = np.linalg.inv(w2c)
    c2w[:3, 1:3] *= -1.0
    return c2w


def _view_bounds(rec, image, all_depths: np.ndarray) -> tuple[float, float]:
    """(near, far) depths along the view's axis of the 3D points it sees."""
    w2c = np.eye(4)
    w2c[:3, :4] = np.asarray(image.cam_from_world().matrix(), np.float64)
    ids = [p.point3D_id for p in image.points2D if p.has_point3D()]
    if len(ids) >= MIN_POINTS_PER_VIEW:
        xyz = np.stack([rec.points3D[i].xyz for i in ids])
        z = (xyz @ w2c[:3, :3].T + w2c[:3, 3])[:, 2]
        z = z[z > 0]
    else:
        z = all_depths
    if z.size == 0:
        z = all_depths
    near, far = np.percentile(z, BOUNDS_PERCENTILES)
    return float(near), float(far)


def _focal_prior(camera_model: str, focal: float, photo: Path) -> str:
    """COLMAP's camera_params string starting the shared camera at ``focal`` pixels (principal
    point at the centre, no distortion) for ``camera_model``."""
    from nerdf.runtime.images import ImageError, image_size

    try:
        w, h = image_size(photo)
    except ImageError as err:
        raise SfmError(str(err)) from None
    params = {"SIMPLE_PINHOLE": [focal, w / 2, h / 2], "PINHOLE": [focal, focal, w / 2, h / 2],
              "SIMPLE_RADIAL": [focal, w / 2, h / 2, 0.0],
              "RADIAL": [focal, w / 2, h / 2, 0.0, 0.0],
              "OPENCV": [focal, focal, w / 2, h / 2, 0.0, 0.0, 0.0, 0.0]}[camera_model]
    return ",".join(f"{v:g}" for v in params)


def _reconstruct(pycolmap, photos: Path, work: Path, camera_model: str, threads: int,
                 seed: int, focal: float | None, log: Callable[[str], None]
                 ) -> tuple[object, dict]:
    db = work / "database.db"
    times = {}
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    if focal is not None:  # known: instead of EXIF's, or COLMAP's guess of 1.2 x the long side
        reader.camera_params = _focal_prior(camera_model, focal, list_photos(photos)[0])
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    t0 = time.perf_counter()
    pycolmap.extract_features(db, photos, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)
    times["features_s"] = round(time.perf_counter() - t0, 2)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    t0 = time.perf_counter()
    pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    times["matching_s"] = round(time.perf_counter() - t0, 2)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = threads
    opts.random_seed = seed
    if focal is not None:  # a known focal stays fixed: a forward rig's small baseline lets a
        # refined focal trade off against depth (measured: 443 px -> 1167 px when refined)
        opts.ba_refine_focal_length = False
        opts.mapper.abs_pose_refine_focal_length = False
    (work / "sparse").mkdir()
    t0 = time.perf_counter()
    recs = pycolmap.incremental_mapping(db, photos, work / "sparse", options=opts)
    times["mapping_s"] = round(time.perf_counter() - t0, 2)
    log(f"sfm: features {times['features_s']} s, matching {times['matching_s']} s, mapping "
        f"{times['mapping_s']} s")
    if not recs:
        raise SfmError(f"{photos}: structure from motion registered no photos (too little "
                       f"texture or overlap between them; take more photos with overlap, or "
                       f"pose them with COLMAP and pass the dataset)")
    return max(recs.values(), key=lambda r: r.num_reg_images()), times


def photos_to_dataset(photos: str | Path, out: str | Path, *, camera_model: str = "SIMPLE_RADIAL",
                      threads: int = 2, seed: int = 0, focal: float | None = None,
                      log: Callable[[str], None] = print) -> dict:
    """Pose the photos in ``photos`` and write an LLFF dataset to ``out`` (see the module
    docstring). Returns the report also written to ``out/sfm.json``.

    ``focal``: the photos' focal length in pixels, when known; it is then held fixed. Without it
    COLMAP starts from the EXIF focal, else 1.2 x the long side, and refines it, which a
    forward-facing capture's small baseline leaves poorly determined.

    Raises SfmError (a ValueError) for too few photos, no pycolmap, or a failed reconstruction;
    ``out`` is written only when everything succeeded.
    """
    photos, out = Path(photos), Path(out)
    files = _check_request(photos, out, camera_model, focal)
    pycolmap = _pycolmap()
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="nerdf-sfm-") as tmp:
        work = Path(tmp)
        rec, times = _reconstruct(pycolmap, photos, work, camera_model, threads, seed, focal,
                                  log)
        image_dir = photos
        if camera_model not in PINHOLE:
            rec, image_dir, times["undistort_s"] = _undistort(pycolmap, rec, photos, work)
        registered = sorted((im for im in rec.images.values() if im.has_pose),
                            key=lambda im: im.name)
        if len(registered) < MIN_PHOTOS:
            raise SfmError(f"{photos}: structure from motion registered only {len(registered)} "
                           f"of {len(files)} photos; take more photos with overlap")
        cams = {im.camera_id for im in registered}
        camera = rec.cameras[next(iter(cams))]
        fx, fy, cx, cy = (float(v) for v in camera.calibration_matrix()[[0, 1, 0, 1], [0, 1, 2, 2]])
        width, height = int(camera.width), int(camera.height)
        rows = _llff_rows(rec, registered, (height, width, 0.5 * (fx + fy)))
        report = {
            "photos": len(files), "registered": len(registered),
            "unregistered": sorted(set(p.name for p in files) - {im.name for im in registered}),
            "camera_model": camera_model, "focal_prior": focal, "width": width, "height": height,
            "focal": [fx, fy], "principal_point": [cx, cy],
            "points3D": int(rec.num_points3D()),
            "mean_reprojection_error_px": round(float(rec.compute_mean_reprojection_error()), 4),
            "seconds": dict(times),
            "pycolmap": getattr(pycolmap, "__version__", "unknown"),
        }
        _write_dataset(out, image_dir, [im.name for im in registered], rows, report, t_start)
    if abs(cx - 0.5 * width) > 1.0 or abs(cy - 0.5 * height) > 1.0:
        log(f"sfm: principal point ({cx:.1f}, {cy:.1f}) is off the centre of {width}x{height}; "
            f"LLFF assumes the centre")
    log(f"sfm: registered {len(registered)} of {len(files)} photos, {report['points3D']} points, "
        f"reprojection error {report['mean_reprojection_error_px']} px -> {out}")
    return report


def _check_request(photos: Path, out: Path, camera_model: str, focal: float | None
                   ) -> list[Path]:
    """The photos to pose, once the arguments and the output folder are known to be good."""
    if focal is not None and not (isinstance(focal, (int, float)) and focal > 0):
        raise SfmError(f"focal must be a positive number of pixels, got {focal!r}")
    if camera_model not in CAMERA_MODELS:
        raise SfmError(f"camera model must be one of {', '.join(CAMERA_MODELS)}, got "
                       f"{camera_model!r}")
    files = list_photos(photos)
    if len(files) < MIN_PHOTOS:
        raise SfmError(f"{photos}: needs at least {MIN_PHOTOS} photos "
                       f"({', '.join(PHOTO_EXTENSIONS)}), found {len(files)}")
    if out.exists() and any(out.iterdir()):
        raise SfmError(f"{out}: output folder exists and is not empty")
    return files


def _undistort(pycolmap, rec, photos: Path, work: Path) -> tuple[object, Path, float]:
    """COLMAP's undistorter: pinhole images and cameras, at a size it chooses. Returns (the
    undistorted reconstruction, its image folder, seconds taken)."""
    t0 = time.perf_counter()
    und = work / "undistorted"
    model_dir = work / "model"
    model_dir.mkdir()
    rec.write(model_dir)
    pycolmap.undistort_images(und, model_dir, photos, output_type="COLMAP")
    return pycolmap.Reconstruction(und / "sparse"), und / "images", round(
        time.perf_counter() - t0, 2)


def _llff_rows(rec, registered: list, hwf: tuple[float, float, float]) -> list[np.ndarray]:
    """poses_bounds.npy's rows (runtime.capture_files.llff_row): each registered pose with the
    shared hwf and the near/far depths of the 3D points it sees (_view_bounds)."""
    all_xyz = np.stack([p.xyz for p in rec.points3D.values()]) if rec.num_points3D() else None
    rows = []
    for im in registered:
        c2w = c2w_opengl(im.cam_from_world())
        w2c = np.linalg.inv(c2w)
        all_z = np.array([1.0])
        if all_xyz is not None:
            all_z = -(all_xyz @ w2c[:3, :3].T + w2c[:3, 3])[:, 2]
            all_z = all_z[all_z > 0] if np.any(all_z > 0) else np.array([1.0])
        rows.append(llff_row(c2w, hwf, _view_bounds(rec, im, all_z)))
    return rows


def _write_dataset(out: Path, image_dir: Path, names: list[str], rows: list[np.ndarray],
                   report: dict, t_start: float) -> None:
    """Write the LLFF dataset all or nothing (runtime.files.build_folder): ``out`` appears, in
    place of the empty folder if there was one, only once images/, poses_bounds.npy and sfm.json
    are complete; a failure or a kill midway leaves it as it was. ``report["seconds"]`` gets
    "total_s", the time since ``t_start`` once the photos are copied."""

    def write(folder: Path) -> None:
        (folder / "images").mkdir()
        for name in names:
            shutil.copy2(image_dir / name, folder / "images" / name)
        np.save(folder / "poses_bounds.npy", np.stack(rows))
        report["seconds"]["total_s"] = round(time.perf_counter() - t_start, 2)
        (folder / "sfm.json").write_text(json.dumps(report, indent=2))

    build_folder(out, write)


def similarity_alignment(estimated: np.ndarray, true: np.ndarray
                         ) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) taking estimated camera-to-world poses [N, 4, 4] onto true ones: SfM recovers
    poses only up to a similarity, so its error is measured after this one. R is the rotation
    closest to sum_i R_true_i R_est_i^T (orientations pin it down even for a flat forward-facing
    rig, where camera centres alone leave a tilt free); then s and t by least squares on the
    camera centres."""
    u, _, vt = np.linalg.svd(sum(g[:3, :3] @ e[:3, :3].T for e, g in zip(estimated, true)))
    rot = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    x, y = estimated[:, :3, 3] @ rot.T, true[:, :3, 3]
    xc, yc = x - x.mean(0), y - y.mean(0)
    scale = float((xc * yc).sum() / (xc ** 2).sum())
    return scale, rot, y.mean(0) - scale * x.mean(0)


def pose_error(estimated: np.ndarray, true: np.ndarray) -> dict:
    """Errors of estimated camera-to-world poses [N, 4, 4] against true ones (same order, any
    frame) after similarity_alignment: rotation error in degrees and camera-centre error as a
    fraction of the true rig's size (mean distance of its centres from their centroid)."""
    scale, rot, trans = similarity_alignment(estimated, true)
    true_c = true[:, :3, 3]
    centre_err = np.linalg.norm(scale * estimated[:, :3, 3] @ rot.T + trans - true_c, axis=1)
    extent = float(np.linalg.norm(true_c - true_c.mean(0), axis=1).mean())
    cos = [(np.trace((rot @ e[:3, :3]).T @ g[:3, :3]) - 1.0) / 2.0
           for e, g in zip(estimated, true)]
    rot_err = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return {"views": len(true), "rotation_deg_median": float(np.median(rot_err)),
            "rotation_deg_max": float(rot_err.max()),
            "centre_rel_median": float(np.median(centre_err) / extent),
            "centre_rel_max": float(centre_err.max() / extent), "rig_extent": extent,
            "scale": scale}
