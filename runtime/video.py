"""Frames -> an H.264 mp4, written atomically (numpy + PyAV; no torch).

    with VideoWriter("path.mp4", fps=30) as video:
        for frame in frames:                 # [H, W, 3] float in [0, 1]
            video.write(frame)
    # or: write_video("path.mp4", frames, fps=30)

PyAV (PyPI ``av``) is an optional dependency, the ``video`` extra (``pip install 'nerdf[video]'``;
the ``train`` extra brings it too): its wheels bundle FFmpeg with libx264, about 130 MB installed,
which the edge image (nerdf-serve, no video) does not carry. Without it, opening a writer raises
VideoError naming the extra.

The encoder is libx264 (yuv420p, crf VIDEO_CRF, the pixel format every player decodes). yuv420p
needs even sides: a frame with an odd width or height gets its last column / row repeated once.
The file is written to a temp file beside the target and renamed into place when closed: an error
(or an exception inside the ``with`` block) leaves no partial file and the previous file, if
any, unchanged.
"""

from __future__ import annotations

import math
import os
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import Iterable

import numpy as np

from .files import temp_beside
from .images import to_uint8

EXTRA_HINT = "install the video extra: pip install 'nerdf[video]'"
ENCODERS = ("libx264", "libopenh264")   # the first one this FFmpeg build has is used
VIDEO_CRF = 18                          # libx264 quality: visually lossless for renders
SUFFIXES = (".mp4",)
MAX_FPS = 1000.0


class VideoError(ValueError):
    """Video output is impossible as asked (no PyAV, no H.264 encoder, bad path, bad frames)."""


def _av():
    try:
        import av
    except ImportError:
        raise VideoError(f"writing an mp4 needs PyAV, which is not installed ({EXTRA_HINT})") from None
    return av


def h264_encoder() -> str:
    """Name of the H.264 encoder PyAV's FFmpeg offers (ENCODERS order); raises VideoError."""
    av = _av()
    for name in ENCODERS:
        try:
            av.codec.Codec(name, "w")
        except Exception:  # PyAV raises UnknownCodecError (a ValueError) or FFmpeg errors
            continue
        return name
    raise VideoError(f"this PyAV's FFmpeg has no H.264 encoder (looked for "
                     f"{', '.join(ENCODERS)}); {EXTRA_HINT} from PyPI wheels, which bundle libx264")


def available() -> bool:
    """Whether mp4 output works here (PyAV installed, with an H.264 encoder)."""
    try:
        h264_encoder()
    except VideoError:
        return False
    return True


def check_fps(fps: float, where: str = "fps") -> float:
    """A positive finite frame rate up to MAX_FPS; raises VideoError naming ``where``."""
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.integer, np.floating)):
        raise VideoError(f"{where} must be a number, got {type(fps).__name__}")
    x = float(fps)
    if not math.isfinite(x) or not 0.0 < x <= MAX_FPS:
        raise VideoError(f"{where} must be in (0, {MAX_FPS:g}], got {x:g}")
    return x


def check_path(path: str | os.PathLike) -> Path:
    """An mp4 target path: suffix .mp4, not a folder; raises VideoError."""
    p = Path(path)
    if p.suffix.lower() not in SUFFIXES:
        raise VideoError(f"{p}: a video path must end in {' or '.join(SUFFIXES)}")
    if p.is_dir():
        raise VideoError(f"{p}: is a folder, not a video file path")
    return p


def _even(a: np.ndarray) -> np.ndarray:
    """[H, W, 3] with the last row / column repeated to make both sides even."""
    h, w = a.shape[:2]
    if h % 2 or w % 2:
        a = np.pad(a, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    return a


class VideoWriter:
    """An mp4 being written: ``write`` frames of one size, then ``close`` (or leave the ``with``).

    Opening creates the temp file beside ``path`` at once, so an unwritable folder fails before
    any frame is rendered. ``abort`` (or an exception in the ``with`` block) removes it.
    """

    def __init__(self, path: str | os.PathLike, fps: float = 30.0, crf: int = VIDEO_CRF) -> None:
        self.path = check_path(path)
        self.fps = check_fps(fps)
        self.frames = 0
        self.size: tuple[int, int] | None = None  # (width, height) of the frames given
        av = _av()
        self._codec = h264_encoder()
        self._crf = int(crf)
        # Frames stream into a temp file beside the target; close() renames it (runtime.files).
        self._tmp = temp_beside(self.path)
        try:
            self._container = av.open(self._tmp, "w", format="mp4")
        except Exception as err:
            Path(self._tmp).unlink(missing_ok=True)
            raise OSError(f"{self.path}: cannot open for writing ({err})") from None
        self._stream = None
        self._done = False

    # ------------------------------------------------------------------------------ writing

    def _open_stream(self, width: int, height: int) -> None:
        # Frame rate as a fraction: 30 -> 30/1, 29.97 -> 2997/100 (the muxer's time base follows).
        rate = Fraction(self.fps).limit_denominator(1001)
        s = self._container.add_stream(self._codec, rate=rate)
        s.width, s.height, s.pix_fmt = width + width % 2, height + height % 2, "yuv420p"
        if self._codec == "libx264":
            s.options = {"crf": str(self._crf)}
        self._stream = s

    def write(self, frame: np.ndarray) -> None:
        """Append one frame: [H, W, 3] float in [0, 1] (NaN -> 0, clipped) or uint8."""
        if self._done:
            raise VideoError(f"{self.path}: the video is already closed")
        a = np.asarray(frame)
        if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
            raise VideoError(f"{self.path}: frame {self.frames} must be [H, W, 3], got shape "
                             f"{list(a.shape)}")
        size = (a.shape[1], a.shape[0])
        if self.size is None:
            self.size = size
            self._open_stream(*size)
        elif size != self.size:
            raise VideoError(f"{self.path}: frame {self.frames} is {size[0]}x{size[1]}, frame 0 "
                             f"{self.size[0]}x{self.size[1]} (one size per video)")
        pixels = a if a.dtype == np.uint8 else to_uint8(a.astype(np.float32, copy=False))
        av = _av()
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(_even(pixels)), format="rgb24")
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> Path:
        """Flush the encoder, finish the file and rename it into place; returns the path."""
        if self._done:
            return self.path
        try:
            if self.frames == 0:
                raise VideoError(f"{self.path}: no frames to write")
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
            with open(self._tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise
        self._done = True
        return self.path

    def abort(self) -> None:
        """Drop the temp file; the target is left as it was."""
        if self._done:
            return
        self._done = True
        try:
            self._container.close()
        except Exception:
            pass
        Path(self._tmp).unlink(missing_ok=True)

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()


def write_video(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float = 30.0) -> Path:
    """Write frames ([H, W, 3] float in [0, 1]) as an H.264 mp4 at ``fps``; returns the path."""
    with VideoWriter(path, fps) as video:
        for frame in frames:
            video.write(frame)
    return video.path
