"""The slab read of a shaded frame, in every form onnxruntime's CPU operators allow, timed side by
side on one synthetic frame.

    python -m nerdf.bench.slab_reads [--frame-size 504x378] [--slabs 48] [--texels 448] [--k 8] [--threads 1]

Prints JSON. A frame model shaded with K slabs (train/upsampler.slab_shading) reads, for every
pixel p and each of its block's K slabs n, the slab table's (log D, r, g, b) bilinearly at the
pixel's texel (x, y):

    v(p, n) = sum over the 4 texels t around (x, y) of  w_t(x, y) * table[n, t]       [4, P K]

That read is most of a frame's time (bench/frame_profile.py: 116 ms of horns' 577 on one
thread). Every form below computes the same [4, P K] from the same inputs, the texel coordinates
x, y [P K] and the slabs n [P K], building what it needs from them inside its graph:

    taps       4 Gathers' indices at once, [4, P K] on [V, 4] rows, Transpose, weights, sum:
               what the exporter writes (train/density_integral.DensityIntegral._depth_at)
    quads      each row holds its texel's 2 x 2 quad (16 values): 1 Gather index a read, the
               16 weights from (1, fx, fy, fx fy) by one MatMul, a same-shape Mul, a sum of 4
    axis1      the table channels-first [4, V], Gather along axis 1: no Transpose
    atlas      GridSample (4-D) on the slabs side by side in one [4, Y, S (X + 2)] image
    volume     GridSample (5-D) on the [4, S, Y, X] volume, z on the slab's node

and, for comparison, ``mpi``: a whole frame composited front to back from all S slabs, each
resampled to the frame by one Resize crop (what an axis-aligned camera would allow; it is not
the same read, so it has no error figure).

The frame is synthetic but laid out as a real one: pixels row by row, each pixel's K slabs
ascending (its 4 x 4 block's), the texel coordinates an affine map of the pixel's with a shift
per slab (280 texels across 504 pixels, as horns' 448-texel tables are seen).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any, Callable

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

from nerdf.runtime import cpu
from nerdf.runtime.cli_common import add_debug, add_threads, add_version, parse_wxh, run_command
from nerdf.runtime.model import session_options

PROG = "python -m nerdf.bench.slab_reads"
FORMS = ("taps", "quads", "axis1", "atlas", "volume", "mpi")
ATLAS_GAP = 2          # empty texels between the atlas's slabs: a bilinear tap never crosses


# ----------------------------------------------------------------------------------------------
# The frame and the reference read


def synthetic_frame(width: int, height: int, slabs: int, texels: int, k: int, seed: int = 0
                    ) -> dict[str, np.ndarray]:
    """A slab table and one frame's reads of it.

    Returns {"table": [S Y X, 4] float32 rows (n Y + j) X + i, "x", "y": [P K] float32 texel
    coordinates in [0, X - 1], "n": [P K] int64 slabs}, P = width * height, pixel-major."""
    if width < 1 or height < 1:
        raise ValueError(f"--frame-size must be at least 1x1, got {width}x{height}")
    if texels < 2:
        raise ValueError(f"--texels must be >= 2, got {texels}")
    if not 1 <= k <= slabs:
        raise ValueError(f"--k must be in [1, --slabs = {slabs}], got {k}")
    rng = np.random.default_rng(seed)
    table = rng.random((slabs * texels * texels, 4), dtype=np.float32)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5, indexing="xy")
    u, v = u.reshape(-1), v.reshape(-1)
    # Each 4 x 4 block's K slabs: K of the S, ascending, from a start that varies by block.
    block = (v // 4).astype(np.int64) * ((width + 3) // 4) + (u // 4).astype(np.int64)
    start = rng.integers(0, slabs - k + 1, size=int(block.max()) + 1)[block]
    n = start[:, None] + np.arange(k)[None]                                    # [P, K]
    scale = 0.56 * (texels - 1) / 447.0 * 504.0 / max(width, 1)   # 280 of 448 texels on 504 px
    margin = 0.2 * (texels - 1)
    shift = 0.04 * n                                                            # parallax
    x = np.clip(margin + u[:, None] * scale + shift, 0, texels - 1)
    y = np.clip(margin + v[:, None] * scale - shift, 0, texels - 1)
    return {"table": table, "x": x.reshape(-1).astype(np.float32),
            "y": y.reshape(-1).astype(np.float32), "n": n.reshape(-1)}


def reference_read(frame: dict[str, np.ndarray], texels: int) -> np.ndarray:
    """The bilinear read in numpy (float64): [4, P K]."""
    x, y, n, table = frame["x"].astype(np.float64), frame["y"].astype(np.float64), frame["n"], \
        frame["table"].astype(np.float64)
    x0 = np.clip(np.floor(x), 0, texels - 2).astype(np.int64)
    y0 = np.clip(np.floor(y), 0, texels - 2).astype(np.int64)
    fx, fy = x - x0, y - y0
    base = n * texels * texels + y0 * texels + x0
    out = np.zeros((4, x.size))
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            out += (table[base + dy * texels + dx] * (wy * wx)[:, None]).T
    return out


# ----------------------------------------------------------------------------------------------
# The forms, as onnx graphs of the frame's inputs x, y [R] float and n [R] int64


_node = helper.make_node


def _const(name: str, value, dtype=np.int64):
    return numpy_helper.from_array(np.asarray(value, dtype), name)


def _corner_nodes(texels: int) -> tuple[list, list]:
    """x, y, n -> row (the (j0, i0) tap's row, int64), fx, fy: the bilinear cell of each read."""
    nodes, inits = [], [_const("lo", 0.0, np.float32), _const("hi", texels - 2.0, np.float32),
                        _const("plane", texels * texels), _const("width", texels)]
    for a in ("x", "y"):
        nodes += [_node("Floor", [a], [f"{a}f"]), _node("Clip", [f"{a}f", "lo", "hi"], [f"{a}0"]),
                  _node("Sub", [a, f"{a}0"], [f"f{a}"]),
                  _node("Cast", [f"{a}0"], [f"{a}i"], to=TensorProto.INT64)]
    nodes += [_node("Mul", ["n", "plane"], ["nb"]), _node("Mul", ["yi", "width"], ["yb"]),
              _node("Add", ["nb", "yb"], ["nyb"]), _node("Add", ["nyb", "xi"], ["row"])]
    return nodes, inits


def _tap_weights() -> list:
    """fx, fy -> w [4, R], taps (0, 0), (0, 1), (1, 0), (1, 1) as (row, column)."""
    return [_node("Sub", ["one", "fx"], ["gx"]), _node("Sub", ["one", "fy"], ["gy"]),
            _node("Mul", ["gy", "gx"], ["w0"]), _node("Mul", ["gy", "fx"], ["w1"]),
            _node("Mul", ["fy", "gx"], ["w2"]), _node("Mul", ["fy", "fx"], ["w3"]),
            *[_node("Unsqueeze", [f"w{t}", "ax0"], [f"w{t}u"]) for t in range(4)],
            _node("Concat", [f"w{t}u" for t in range(4)], ["w"], axis=0)]


def _taps_graph(table: np.ndarray, texels: int, axis1: bool) -> tuple[list, list]:
    corners, inits = _corner_nodes(texels)
    offsets = [[0], [1], [texels], [texels + 1]]
    inits += [_const("offsets", offsets), _const("ax0", [0]), _const("ax1", [1]),
              _const("one", 1.0, np.float32),
              numpy_helper.from_array(np.ascontiguousarray(table.T) if axis1 else table, "table")]
    nodes = corners + _tap_weights() + [
        _node("Unsqueeze", ["row", "ax0"], ["row1"]), _node("Add", ["row1", "offsets"], ["idx"])]
    if axis1:     # [4, V] gathered along axis 1: [4 channels, 4 taps, R] at once
        nodes += [_node("Gather", ["table", "idx"], ["g"], axis=1),
                  _node("Unsqueeze", ["w", "ax0"], ["wc"]), _node("Mul", ["g", "wc"], ["m"])]
    else:         # [4 taps, R, 4] -> channels first [4, 4 taps, R]
        nodes += [_node("Gather", ["table", "idx"], ["g"]),
                  _node("Transpose", ["g"], ["gt"], perm=[2, 0, 1]),
                  _node("Unsqueeze", ["w", "ax0"], ["wc"]), _node("Mul", ["gt", "wc"], ["m"])]
    nodes.append(_node("ReduceSum", ["m", "ax1"], ["out"], keepdims=0))
    return nodes, inits


def quad_rows(table: np.ndarray, texels: int) -> np.ndarray:
    """[V, 16]: row r holds rows r, r + 1, r + X, r + X + 1 of ``table``, channel-major
    (c * 4 + tap); past the table's end, zeros (no read's (j0, i0) is there)."""
    v = table.shape[0]
    quads = np.zeros((v, 16), np.float32)
    for tap, offset in enumerate((0, 1, texels, texels + 1)):
        quads[: v - offset, tap::4] = table[offset:]
    return quads


def _quads_graph(table: np.ndarray, texels: int) -> tuple[list, list]:
    corners, inits = _corner_nodes(texels)
    # w_tap = a + b fx + c fy + d fx fy: (1 - fx)(1 - fy), fx (1 - fy), (1 - fx) fy, fx fy
    per_tap = np.array([[1, -1, -1, 1], [0, 1, 0, -1], [0, 0, 1, -1], [0, 0, 0, 1]], np.float32)
    basis = np.tile(per_tap.T, (1, 4))                                    # [4, 16], c * 4 + tap
    inits += [numpy_helper.from_array(quad_rows(table, texels), "table"),
              numpy_helper.from_array(basis, "basis"), _const("ax1", [1]), _const("ax2", [2]),
              _const("quad", [-1, 4, 4]), _const("one", 1.0, np.float32)]
    nodes = corners + [
        _node("Mul", ["fx", "fy"], ["fxy"]), _node("Mul", ["fx", "lo"], ["zero"]),
        _node("Add", ["zero", "one"], ["ones"]),
        *[_node("Unsqueeze", [a, "ax1"], [a + "u"]) for a in ("ones", "fx", "fy", "fxy")],
        _node("Concat", ["onesu", "fxu", "fyu", "fxyu"], ["b"], axis=1),
        _node("MatMul", ["b", "basis"], ["w16"]),
        _node("Gather", ["table", "row"], ["g"]), _node("Mul", ["g", "w16"], ["m"]),
        _node("Reshape", ["m", "quad"], ["mq"]), _node("ReduceSum", ["mq", "ax2"], ["s"], keepdims=0),
        _node("Transpose", ["s"], ["out"], perm=[1, 0])]
    return nodes, inits


def _gridsample_graph(table: np.ndarray, texels: int, slabs: int, volume: bool
                      ) -> tuple[list, list]:
    planes = table.reshape(slabs, texels, texels, 4)
    scale_y = 2.0 / (texels - 1)
    if volume:
        image = np.ascontiguousarray(planes.transpose(3, 0, 1, 2))[None]       # [1, 4, S, Y, X]
        step, scale_x, scale_z = 0, scale_y, 2.0 / max(slabs - 1, 1)
    else:
        step = texels + ATLAS_GAP                                             # atlas columns
        image = np.zeros((1, 4, texels, slabs * step), np.float32)
        for s in range(slabs):
            image[0, :, :, s * step: s * step + texels] = planes[s].transpose(2, 0, 1)
        scale_x, scale_z = 2.0 / (image.shape[-1] - 1), 0.0
    inits = [numpy_helper.from_array(image, "image"), _const("one", 1.0, np.float32),
             _const("sx", scale_x, np.float32), _const("sy", scale_y, np.float32),
             _const("ax1", [1]), _const("channels", [4, -1])]
    nodes = [_node("Cast", ["n"], ["nf"], to=TensorProto.FLOAT),
             _node("Mul", ["y", "sy"], ["gy0"]), _node("Sub", ["gy0", "one"], ["gy"])]
    if volume:    # z on the slab's node: the trilinear read's weight of the next slab is 0
        inits.append(_const("sz", scale_z, np.float32))
        nodes += [_node("Mul", ["x", "sx"], ["gx0"]), _node("Mul", ["nf", "sz"], ["gz0"]),
                  _node("Sub", ["gz0", "one"], ["gz"])]
    else:         # the slab's columns in the atlas
        inits.append(_const("step", float(step), np.float32))
        nodes += [_node("Mul", ["nf", "step"], ["nx"]), _node("Add", ["x", "nx"], ["xa"]),
                  _node("Mul", ["xa", "sx"], ["gx0"])]
    nodes.append(_node("Sub", ["gx0", "one"], ["gx"]))
    coords = ["gx", "gy", "gz"] if volume else ["gx", "gy"]
    nodes += [*[_node("Unsqueeze", [c, "ax1"], [c + "u"]) for c in coords],
              _node("Concat", [c + "u" for c in coords], ["g2"], axis=1),
              _node("Reshape", ["g2", "grid_shape"], ["grid"]),
              # opset 20: GridSample takes 5-D inputs, and names bilinear "linear"
              _node("GridSample", ["image", "grid"], ["gs"], mode="linear", align_corners=1,
                    padding_mode="border"),
              _node("Reshape", ["gs", "channels"], ["out"])]
    inits.append(_const("grid_shape", [1, 1, 1, -1, 3] if volume else [1, 1, -1, 2]))
    return nodes, inits


def _mpi_graph(table: np.ndarray, texels: int, slabs: int, width: int, height: int
               ) -> tuple[list, list]:
    """All S slabs resampled to the frame by one Resize crop each (roi [8 S]) and composited
    front to back: alpha = 1 - exp(-D), C += T alpha rgb, T *= 1 - alpha."""
    planes = table.reshape(slabs, texels, texels, 4).transpose(0, 3, 1, 2)
    inits = [_const("sizes", [1, 4, height, width]), _const("one", 1.0, np.float32),
             _const("c0", [0]), _const("c1", [1]), _const("c4", [4]), _const("ax1", [1])]
    nodes = []
    for s in range(slabs):
        inits += [numpy_helper.from_array(np.ascontiguousarray(planes[s:s + 1]), f"slab{s}"),
                  _const(f"r{s}a", [8 * s]), _const(f"r{s}b", [8 * s + 8])]
        nodes += [_node("Slice", ["roi", f"r{s}a", f"r{s}b"], [f"roi{s}"]),
                  _node("Resize", [f"slab{s}", f"roi{s}", "", "sizes"], [f"img{s}"], mode="linear",
                        coordinate_transformation_mode="tf_crop_and_resize"),
                  _node("Slice", [f"img{s}", "c0", "c1", "ax1"], [f"d{s}"]),
                  _node("Slice", [f"img{s}", "c1", "c4", "ax1"], [f"rgb{s}"]),
                  _node("Neg", [f"d{s}"], [f"nd{s}"]), _node("Exp", [f"nd{s}"], [f"keep{s}"]),
                  _node("Sub", ["one", f"keep{s}"], [f"alpha{s}"])]
        if s == 0:
            nodes += [_node("Mul", ["alpha0", "rgb0"], ["C0"]), _node("Identity", ["keep0"], ["T0"])]
        else:
            nodes += [_node("Mul", [f"T{s - 1}", f"alpha{s}"], [f"w{s}"]),
                      _node("Mul", [f"w{s}", f"rgb{s}"], [f"wc{s}"]),
                      _node("Add", [f"C{s - 1}", f"wc{s}"], [f"C{s}"]),
                      _node("Mul", [f"T{s - 1}", f"keep{s}"], [f"T{s}"])]
    nodes.append(_node("Identity", [f"C{slabs - 1}"], ["out"]))
    return nodes, inits


def build_form(form: str, frame: dict[str, np.ndarray], texels: int, slabs: int,
               frame_size: tuple[int, int]) -> tuple[bytes, dict[str, np.ndarray]]:
    """(serialised onnx model, feeds) of one form."""
    table = frame["table"]
    floats = lambda name: helper.make_tensor_value_info(name, TensorProto.FLOAT, [None])  # noqa: E731
    inputs = [floats("x"), floats("y"), helper.make_tensor_value_info("n", TensorProto.INT64, [None])]
    feeds = {"x": frame["x"], "y": frame["y"], "n": frame["n"]}
    opset = 20
    if form in ("taps", "axis1"):
        nodes, inits = _taps_graph(table, texels, axis1=form == "axis1")
    elif form == "quads":
        nodes, inits = _quads_graph(table, texels)
    elif form in ("atlas", "volume"):
        nodes, inits = _gridsample_graph(table, texels, slabs, volume=form == "volume")
    elif form == "mpi":
        nodes, inits = _mpi_graph(table, texels, slabs, *frame_size)
        rois = [[0, 0, 0.1 + 0.002 * s, 0.12 + 0.002 * s, 1, 1, 0.75 + 0.003 * s, 0.76 + 0.003 * s]
                for s in range(slabs)]
        inputs = [helper.make_tensor_value_info("roi", TensorProto.FLOAT, [8 * slabs])]
        feeds = {"roi": np.asarray(rois, np.float32).reshape(-1)}
        opset = 18
    else:
        raise ValueError(f"--forms: unknown form {form!r} (known: {', '.join(FORMS)})")
    graph = helper.make_graph(nodes, form, inputs,
                              [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    return model.SerializeToString(), feeds


def time_forms(frame_size: tuple[int, int], slabs: int, texels: int, k: int,
               forms: tuple[str, ...] = FORMS, threads: int = 1, repeats: int = 3,
               clock: Callable[[], float] = time.perf_counter) -> dict[str, Any]:
    """Every form's ms a frame (best of ``repeats`` rounds, the forms interleaved within each
    round after one warm-up each) and its largest error against ``reference_read``."""
    if repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {repeats}")
    width, height = frame_size
    frame = synthetic_frame(width, height, slabs, texels, k)
    reference = reference_read(frame, texels)
    sessions, rows = {}, {}
    for form in forms:
        model, feeds = build_form(form, frame, texels, slabs, frame_size)
        session = ort.InferenceSession(model, session_options(threads),
                                       providers=["CPUExecutionProvider"])
        out = session.run(None, feeds)[0]
        error = None if form == "mpi" else float(np.abs(out.reshape(4, -1) - reference).max())
        sessions[form] = (session, feeds)
        rows[form] = {"ms": float("inf"), "max_error": error}
    for _ in range(repeats):
        for form, (session, feeds) in sessions.items():
            start = clock()
            session.run(None, feeds)
            rows[form]["ms"] = min(rows[form]["ms"], (clock() - start) * 1000.0)
    reads = width * height * k
    for form, row in rows.items():
        row["ns_per_read"] = None if form == "mpi" else row["ms"] * 1e6 / reads
        if "taps" in rows and form != "taps":
            row["vs_taps"] = rows["taps"]["ms"] / row["ms"]
    return {"frame": f"{width}x{height}", "slabs": slabs, "texels": texels, "k": k,
            "reads": reads, "threads": threads, "repeats": repeats, "forms": rows,
            "cpu": cpu.describe()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    add_version(p)
    p.add_argument("--frame-size", default="504x378", help="frame WxH (default 504x378)")
    p.add_argument("--slabs", type=int, default=48, help="slabs S of the table (default 48)")
    p.add_argument("--texels", type=int, default=448, help="texels X = Y of each slab (default 448)")
    p.add_argument("--k", type=int, default=8, help="slabs each pixel reads (default 8)")
    p.add_argument("--forms", default=",".join(FORMS), help="comma-separated forms to time (default: all)")
    p.add_argument("--repeats", type=int, default=3, help="timed rounds, the best kept (default 3)")
    add_threads(p, "onnxruntime intra-op threads", default=1)
    add_debug(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        size = parse_wxh(args.frame_size, "--frame-size")
        forms = tuple(f.strip() for f in args.forms.split(",") if f.strip())
        unknown = [f for f in forms if f not in FORMS]
        if not forms or unknown:
            raise ValueError(f"--forms: unknown or no form {unknown or args.forms!r} "
                             f"(known: {', '.join(FORMS)})")
        print(json.dumps(time_forms(size, args.slabs, args.texels, args.k, forms,
                                    args.threads, args.repeats), indent=2))
        return 0
    return run_command(PROG, body, debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
