"""Image files for the runtime: PNG / EXR writing and reading through OpenImageIO, torch-free.

Colour values are written as the model produces them: the rgb a nerdf model renders lives in the
value space of its training images (the 8-bit files' own, display-encoded values), so a PNG gets
round(255 * clip(rgb, 0, 1)) with no transfer function applied, and an EXR keeps the same values
as floats (not linearised; tagged with the colour space attribute below so tools can tell).
Every file is written to a hidden temporary file in the target folder and renamed over the
target, so a crash or a full disk never leaves a half-written image under the final name.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np
import OpenImageIO as oiio

from .files import FolderNotWritable, atomic_write

EXR_COMPRESSION = "zip"
# (position, rgb) anchors of the depth colour map: dark violet (far) through red and orange to
# pale yellow (near). Monotonic in lightness, so it reads correctly in greyscale too.
DEPTH_MAP_ANCHORS = (
    (0.00, (0.05, 0.02, 0.14)),
    (0.25, (0.33, 0.07, 0.47)),
    (0.50, (0.76, 0.19, 0.36)),
    (0.75, (0.97, 0.53, 0.16)),
    (1.00, (0.99, 0.95, 0.62)),
)
DEPTH_PERCENTILES = (1.0, 99.0)  # robust range of inverse depth when near/far are not given


class ImageError(ValueError):
    """An image cannot be written or read; the message names the file."""


# --------------------------------------------------------------------------- helpers


def _check_rgb(rgb: np.ndarray, where: str) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ImageError(f"{where}: rgb must be [H, W, 3], got shape {a.shape}")
    return a


def _check_plane(x: np.ndarray | None, shape: tuple[int, int], where: str, name: str
                 ) -> np.ndarray | None:
    if x is None:
        return None
    a = np.asarray(x, np.float32)
    if a.shape == (*shape, 1):
        a = a[..., 0]
    if a.shape != shape:
        raise ImageError(f"{where}: {name} must be [H, W] = {list(shape)}, got shape {a.shape}")
    return a


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """[..., C] float in [0, 1] -> uint8 by rounding to nearest; NaN -> 0, values clipped."""
    x = np.nan_to_num(np.asarray(rgb, np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    return np.floor(np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _atomic(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """files.atomic_write with the target's extension on the temp file (OpenImageIO picks the
    format by it); a folder that cannot be written raises ImageError naming ``path``."""
    path = Path(path)
    try:
        return atomic_write(path, write, suffix=path.suffix, prefix=f".{path.stem}.")
    except FolderNotWritable as err:
        raise ImageError(str(err)) from None


def _write_oiio(tmp: str, fmt_name: str, pixels: np.ndarray, spec: oiio.ImageSpec, target: Path
                ) -> None:
    out = oiio.ImageOutput.create(fmt_name)
    if out is None:
        raise ImageError(f"{target}: OpenImageIO cannot write {fmt_name} ({oiio.geterror().strip()})")
    if not out.open(tmp, spec):
        raise ImageError(f"{target}: cannot open for writing ({out.geterror().strip()})")
    ok = out.write_image(np.ascontiguousarray(pixels))
    err = out.geterror().strip() if not ok else ""
    out.close()
    if not ok:
        raise ImageError(f"{target}: write failed ({err})")
    if fmt_name == "png" and not _ends_with_iend(tmp):
        raise ImageError(f"{target}: write failed (the file is truncated: disk full or file size "
                         f"limit?)")


_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # the last chunk of every PNG, always these bytes


def _ends_with_iend(path: str) -> bool:
    """True when a PNG file ends with its IEND chunk.

    OpenImageIO's PNG writer reports success even when the disk fills up or a file size limit
    cuts the file short (libpng's write errors are not passed on), so a truncated frame would
    otherwise be renamed into place as if it were whole. Every truncation loses the IEND chunk.
    """
    with open(path, "rb") as fh:
        fh.seek(0, os.SEEK_END)
        if fh.tell() < len(_PNG_IEND):
            return False
        fh.seek(-len(_PNG_IEND), os.SEEK_END)
        return fh.read() == _PNG_IEND


# --------------------------------------------------------------------------- PNG / EXR


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    """Write rgb [H, W, 3] float in [0, 1] as an 8-bit PNG (rounded, clipped), atomically."""
    a = to_uint8(_check_rgb(rgb, str(path)))
    spec = oiio.ImageSpec(a.shape[1], a.shape[0], 3, oiio.UINT8)
    return _atomic(path, lambda tmp: _write_oiio(tmp, "png", a, spec, Path(path)))


def write_exr(path: str | os.PathLike, rgb: np.ndarray, depth: np.ndarray | None = None,
              opacity: np.ndarray | None = None, half: bool = False) -> Path:
    """Write an OpenEXR file with channels R, G, B[, A = opacity][, Z = depth], atomically.

    Args:
        rgb: [H, W, 3]; depth, opacity: [H, W] or None.
        half: store R, G, B, A as 16-bit half floats (Z stays 32-bit float: half has only 11
            bits of mantissa, too few for depth).
    """
    where = str(path)
    rgb = _check_rgb(rgb, where).astype(np.float32)
    h, w = rgb.shape[:2]
    planes, names = [rgb], ["R", "G", "B"]
    opacity = _check_plane(opacity, (h, w), where, "opacity")
    depth = _check_plane(depth, (h, w), where, "depth")
    if opacity is not None:
        planes.append(opacity[..., None])
        names.append("A")
    if depth is not None:
        planes.append(depth[..., None])
        names.append("Z")
    pixels = np.concatenate(planes, axis=-1)
    spec = oiio.ImageSpec(w, h, len(names), oiio.HALF if half else oiio.FLOAT)
    if half and "Z" in names:
        spec.channelformats = tuple(oiio.TypeDesc(oiio.FLOAT if n == "Z" else oiio.HALF)
                                    for n in names)
    spec.channelnames = tuple(names)
    spec.alpha_channel = names.index("A") if "A" in names else -1
    spec.z_channel = names.index("Z") if "Z" in names else -1
    spec.attribute("compression", EXR_COMPRESSION)
    # Straight (unassociated) colour: rgb is already composited over the background.
    spec.attribute("oiio:UnassociatedAlpha", 1)
    spec.attribute("nerdf:values", "model rgb in the training images' value space (not linearised)")
    return _atomic(path, lambda tmp: _write_oiio(tmp, "openexr", pixels, spec, Path(path)))


def _encode(suffix: str, write: Callable[[Path], object]) -> bytes:
    with tempfile.TemporaryDirectory(prefix="nerdf-img-") as tmp:
        target = Path(tmp) / f"image{suffix}"
        write(target)
        return target.read_bytes()


def encode_png(rgb: np.ndarray) -> bytes:
    """The bytes of the PNG write_png would write."""
    return _encode(".png", lambda p: write_png(p, rgb))


def encode_exr(rgb: np.ndarray, depth: np.ndarray | None = None,
               opacity: np.ndarray | None = None, half: bool = False) -> bytes:
    """The bytes of the EXR write_exr would write."""
    return _encode(".exr", lambda p: write_exr(p, rgb, depth, opacity, half))


# --------------------------------------------------------------------------- depth


def colormap(x: np.ndarray) -> np.ndarray:
    """[...] values in [0, 1] -> [..., 3] colours (DEPTH_MAP_ANCHORS, piecewise linear)."""
    x = np.clip(np.nan_to_num(np.asarray(x, np.float32), nan=0.0), 0.0, 1.0)
    pos = np.array([p for p, _ in DEPTH_MAP_ANCHORS], np.float32)
    cols = np.array([c for _, c in DEPTH_MAP_ANCHORS], np.float32)
    return np.stack([np.interp(x, pos, cols[:, k]) for k in range(3)], axis=-1).astype(np.float32)


def _valid_depth(depth: np.ndarray, opacity: np.ndarray | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(valid mask, mask of pixels that set the range, clipped opacity or None)."""
    valid = np.isfinite(depth) & (depth > 0)
    alpha = None
    if opacity is not None:
        alpha = np.clip(np.nan_to_num(_check_plane(opacity, depth.shape, "depth", "opacity")), 0, 1)
    ranged = valid if alpha is None else valid & (alpha > 0.5)
    return valid, (ranged if ranged.any() else valid), alpha


def depth_range(depth: np.ndarray, opacity: np.ndarray | None = None) -> tuple[float, float]:
    """(near, far) for colorize_depth from one frame: the 99th / 1st percentiles of inverse depth
    over pixels that hit something (opacity > 0.5). Reuse it for a whole path to avoid flicker."""
    depth = np.asarray(depth, np.float32)
    _, ranged, _ = _valid_depth(depth, opacity)
    if not ranged.any():
        return 1.0, 2.0
    lo, hi = np.percentile(1.0 / depth[ranged], DEPTH_PERCENTILES)
    hi = max(float(hi), float(lo) * (1 + 1e-3), 1e-12)
    return 1.0 / hi, 1.0 / max(float(lo), 1e-12)


def colorize_depth(depth: np.ndarray, opacity: np.ndarray | None = None,
                   near: float | None = None, far: float | None = None) -> np.ndarray:
    """Depth [H, W] -> colour [H, W, 3] float, near = bright.

    Inverse depth is mapped to [0, 1] between 1/far and 1/near (default: depth_range of this
    frame), so near structure gets most of the range as in a disparity map. Pixels with
    non-finite or non-positive depth are black; with ``opacity`` the colour fades to black where
    the ray hit nothing.
    """
    depth = np.asarray(depth, np.float32)
    if depth.ndim != 2:
        raise ImageError(f"depth must be [H, W], got shape {depth.shape}")
    valid, _, alpha = _valid_depth(depth, opacity)
    if near is None or far is None:
        near, far = depth_range(depth, opacity)
    lo, hi = 1.0 / float(far), 1.0 / float(near)
    if not hi > lo:
        hi = lo + max(abs(lo) * 1e-3, 1e-12)  # a flat depth map: one colour
    inv = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0)
    out = colormap((inv - lo) / (hi - lo)) * valid[..., None]
    if alpha is not None:
        out = out * alpha[..., None]
    return out.astype(np.float32)


def depth_to_png(path: str | os.PathLike, depth: np.ndarray, opacity: np.ndarray | None = None,
                 near: float | None = None, far: float | None = None) -> Path:
    """Write a colour-mapped depth image (colorize_depth) as an 8-bit PNG, atomically."""
    return write_png(path, colorize_depth(depth, opacity, near, far))


# --------------------------------------------------------------------------- reading


@contextlib.contextmanager
def _opened(path: str | os.PathLike):
    """An OpenImageIO ImageInput on ``path``, closed afterwards; ImageError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: image file not found")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ImageError(f"{path}: cannot open image ({oiio.geterror().strip()})")
    try:
        yield inp
    finally:
        inp.close()


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read any image OpenImageIO knows as float32 [H, W, C] (8-bit data scaled to [0, 1])."""
    with _opened(path) as inp:
        spec = inp.spec()
        pixels = inp.read_image(0, 0, 0, spec.nchannels, "float")
        if pixels is None:
            raise ImageError(f"{path}: cannot read pixels ({inp.geterror().strip()})")
        return np.asarray(pixels, np.float32).reshape(spec.height, spec.width, spec.nchannels)


def channel_names(path: str | os.PathLike) -> list[str]:
    """The channel names of an image file (e.g. ["R", "G", "B", "A", "Z"])."""
    with _opened(path) as inp:
        return list(inp.spec().channelnames)


def image_header(path: str | os.PathLike) -> tuple[int, int, int]:
    """(width, height, channels) of an image file from its header alone (no pixels decoded)."""
    with _opened(path) as inp:
        spec = inp.spec()
        return int(spec.width), int(spec.height), int(spec.nchannels)


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image file from its header alone."""
    return image_header(path)[:2]
