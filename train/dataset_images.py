"""A dataset's pixels on disk: image headers and decoding (OpenImageIO, numpy), area
downsampling, and the built-in scenes' depth maps (.npy, one per view or stacked).

Failures raise DatasetError naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nerdf.train.dataset_plan import DatasetError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff")


def image_shape(path: Path) -> tuple[int, int, int]:
    """(height, width, channels) of an image file without decoding its pixels."""
    from nerdf.runtime.images import ImageError, image_header

    try:
        w, h, c = image_header(path)
    except ImageError as err:
        raise DatasetError(str(err)) from None
    return h, w, c


def list_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir()
                  if p.is_file() and not p.name.startswith(".")
                  and p.suffix.lower() in IMAGE_EXTENSIONS)


def same_size(images: list[Path]) -> tuple[int, int]:
    """(height, width) shared by all images; every header is read to check it."""
    h0, w0, _ = image_shape(images[0])
    for p in images[1:]:
        h, w, _ = image_shape(p)
        if (h, w) != (h0, w0):
            raise DatasetError(f"{p}: image is {w}x{h}, but {images[0].name} is {w0}x{h0} "
                               f"(one image size per dataset)")
    return h0, w0


def frame_image(root: Path, file_path: str | None, where: str) -> Path:
    """The image a frame's file_path names; Blender paths may lack the extension."""
    if file_path is None:
        raise DatasetError(f"{where} is missing key 'file_path' (the frame's image)")
    base = (root / file_path)
    tried = [base] if base.suffix.lower() in IMAGE_EXTENSIONS else []
    tried += [base.with_name(base.name + ext) for ext in (".png", ".jpg", ".jpeg", ".exr")]
    for p in tried:
        if p.is_file():
            return p
    raise DatasetError(f"{where} (file_path {file_path!r}): image not found (tried "
                       f"{', '.join(str(p) for p in tried)})")


def read_image(path: Path, background: np.ndarray, size: tuple[int, int],
               factor: int) -> np.ndarray:
    """Decode an image to [H / factor, W / factor, 3] float32 in [0, 1].

    Alpha is read unassociated (as PNG stores it) and composited as rgb * a + bg * (1 - a), which
    is what NeRF's loaders do with the raw file values; then factor x factor blocks are averaged.
    8- and 16-bit files are decoded natively and converted by numpy (much faster than asking
    OpenImageIO for float), and opaque images are averaged before the conversion.

    Args:
        size: the (height, width) the file must have (from the plan's header pass).
    """
    import OpenImageIO as oiio

    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise DatasetError(f"{path}: cannot open image ({oiio.geterror().strip()})")
    try:
        spec = inp.spec()
        nch = spec.nchannels
        native = {oiio.UINT8: ("uint8", 255.0), oiio.UINT16: ("uint16", 65535.0)}
        fmt, peak = native.get(spec.format.basetype, ("float", 1.0))
        pixels = inp.read_image(0, 0, 0, nch, fmt)
        if pixels is None:
            raise DatasetError(f"{path}: cannot decode image ({inp.geterror().strip()})")
    finally:
        inp.close()
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    if pixels.shape[:2] != tuple(size):
        raise DatasetError(f"{path}: image is {pixels.shape[1]}x{pixels.shape[0]}, expected "
                           f"{size[1]}x{size[0]}")
    if nch in (1, 3):
        out = area_downsample(pixels, factor) * np.float32(1 / peak)
    else:  # grey + alpha, RGBA (extra channels beyond the fourth are ignored)
        colour, a = (pixels[..., :1], pixels[..., 1:2]) if nch == 2 else (pixels[..., :3],
                                                                           pixels[..., 3:4])
        alpha = np.clip(a * np.float32(1 / peak), 0.0, 1.0)
        colour = np.broadcast_to(colour, (*colour.shape[:2], 3)) * np.float32(1 / peak)
        out = area_downsample(colour * alpha + background.astype(np.float32) * (1.0 - alpha),
                              factor)
    if out.shape[-1] == 1:
        out = np.repeat(out, 3, axis=-1)
    return np.clip(out, 0.0, 1.0)


def area_downsample(arr: np.ndarray, factor: int) -> np.ndarray:
    """Average factor x factor blocks of [H, W, ...] into float32; a bottom/right remainder is
    cropped. Rows are summed first (contiguous memory), then columns, which is several times
    faster than one reduction over both block axes."""
    if factor == 1:
        return arr.astype(np.float32, copy=False)
    h, w = arr.shape[0] // factor, arr.shape[1] // factor
    rest = arr.shape[2:]
    rows = arr[:h * factor, :w * factor].reshape(h, factor, w * factor, *rest)
    rows = rows.sum(axis=1, dtype=np.float32)
    return rows.reshape(h, w, factor, *rest).sum(axis=2) * np.float32(1.0 / factor ** 2)


# ----------------------------------------------------------------------------------------------
# Depth maps (built-in scenes)


def read_npy(path: Path, mmap: bool = False) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False, mmap_mode="r" if mmap else None)
    except (OSError, ValueError, EOFError) as err:
        raise DatasetError(f"{path}: not a readable .npy array ({err})") from None


def _depth_candidates(root: Path, image: Path, rel: Path | None) -> list[Path]:
    """Per-view depth files we accept, most specific first."""
    out = []
    if rel is not None:
        out.append(root / "depth" / rel.with_suffix(".npy"))
    out.append(root / "depth" / f"{image.stem}.npy")
    return out


def find_depths(root: Path, images: list[Path], rels: list[Path | None],
                stacked: list[tuple[Path, list[int]]]) -> list | None:
    """Depth sources for each view, or None when the dataset has no depth.

    Args:
        stacked: (npy path, view indices it covers in order) candidates for [n, H, W] stacks.
    Returns:
        per view, a Path (one npy per view) or (Path, index) into a stacked npy.
    """
    refs: list = [None] * len(images)
    for path, views in stacked:
        if path.is_file():
            for k, v in enumerate(views):
                refs[v] = (path, k)
    for v, (image, rel) in enumerate(zip(images, rels)):
        if refs[v] is None:
            refs[v] = next((p for p in _depth_candidates(root, image, rel) if p.is_file()), None)
    if all(r is None for r in refs):
        return None
    # Views without a file stay None (their depth is NaN); plan_dataset warns about those kept.
    return refs


def check_stacked_depth(path: Path, n: int, size: tuple[int, int]) -> None:
    if not path.is_file():
        return
    arr = read_npy(path, mmap=True)
    if arr.shape != (n, *size):
        raise DatasetError(f"{path}: depth must have shape {(n, *size)} (views, height, width), "
                           f"got {arr.shape}")


def read_depth(ref, size: tuple[int, int]) -> np.ndarray:
    if isinstance(ref, tuple):
        path, k = ref
        depth = np.asarray(read_npy(path, mmap=True)[k], np.float32)
    else:
        path = ref
        depth = read_npy(path)
        if depth.ndim == 3 and depth.shape[-1] == 1:
            depth = depth[..., 0]
        if depth.shape != size:
            raise DatasetError(f"{path}: depth must have shape {size} (the image's height, "
                               f"width), got {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating) and not np.issubdtype(depth.dtype, np.integer):
        raise DatasetError(f"{path}: depth must be numeric, got dtype {depth.dtype}")
    return depth.astype(np.float32)
