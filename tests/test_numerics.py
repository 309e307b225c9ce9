"""Numerical safety (issue 6, item 2): finite outputs for any finite pose, in torch and onnxruntime.

Property tests (hypothesis) over the rays that break naive NeRF code: rays grazing or parallel to
the NDC near plane (d_z ~ 0) and pointing away from the scene, cameras behind / past the near
plane, coordinates and direction scales from 1e-8 to 1e8 (and float32's extremes), zero-length
directions. Three groups:

- torch model: RaySpace, encode_rays and Student forward (NDC and bounded scenes, both heads);
- exported graph: the ONNX file nerdf-export writes, run by onnxruntime on the same rays;
- runtime pose -> rays path: runtime.cameras.Camera -> NerdfModel.render_camera / render_rays.

Zero-length directions are handled in the graph (a finite render: background, opacity 0, for
bounded scenes) rather than rejected, because the graph is the contract and may be run without our
runtime; runtime.cameras never produces them (a pixel's camera-space direction has z = -1).
Cameras whose rays do not fit float32 are rejected by Camera itself (CameraError).

NERDF_NUMERICS_EXAMPLES scales the number of examples per property (default below).
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from helpers.poses import quaternion_rotation
from nerdf.export import onnx_export as ox
from nerdf.runtime import contract
from nerdf.runtime.cameras import Camera, CameraError, ndc_rays, rays_for_pixels
from nerdf.runtime.contract import SceneInfo
from nerdf.runtime.model import NerdfModel
from nerdf.train.encoding import encode_rays, spherical_harmonics, stratified_s
from nerdf.train.rayspace import RaySpace
from nerdf.train.student import Student, StudentConfig

EXAMPLES = int(os.environ.get("NERDF_NUMERICS_EXAMPLES", "150"))
# Shrinking is off unless asked for: on a loaded 2-core machine it took over five minutes for one
# failure of these batched-ray strategies; the unshrunk failing example is still printed.
PHASES = [Phase.explicit, Phase.reuse, Phase.generate]
if os.environ.get("NERDF_NUMERICS_SHRINK"):
    PHASES.append(Phase.shrink)
PROPERTY = settings(max_examples=EXAMPLES, deadline=None, phases=PHASES,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
F32_MAX = float(np.finfo(np.float32).max)
W, H = 32, 24


def ndc_scene() -> SceneInfo:
    cam = Camera(np.eye(4), 30.0, 30.0, W / 2, H / 2, W, H)
    return SceneInfo(kind="ndc", near=1.0, far=8.0, background=[0.0, 0.0, 0.0],
                     ndc={"width": W, "height": H, "focal": 30.0, "near": 1.0},
                     default_camera=cam.to_dict())


def bounded_scene() -> SceneInfo:
    c2w = np.eye(4)
    c2w[2, 3] = 4.0
    cam = Camera.from_fov(c2w, 45.0, W, H)
    return SceneInfo(kind="bounded", near=2.0, far=6.0, background=[1.0, 0.5, 0.25],
                     pos_scale=2.0, default_camera=cam.to_dict())


SCENES = {"ndc": ndc_scene, "bounded": bounded_scene}


def make_student(scene: SceneInfo, head: str = "fourier", seed: int = 0) -> Student:
    """A depth-2, width-32 random student whose last layer is scaled up (as in test_export) so
    colour and density vary over rays instead of sitting at the init's flat output."""
    torch.manual_seed(seed)
    config = StudentConfig(head=head, depth=2, width=32, n_fourier=4, n_points=4, n_samples=16)
    student = Student(config, scene).eval()
    with torch.no_grad():
        student.mlp.out.weight.mul_(8.0)
    return student

# --------------------------------------------------------------------------- strategies
#
# Hypothesis draws small integer codes, mapped here onto a table of signed log-spaced numbers:
# drawing floats one by one through composite strategies cost ~50 ms per 12-ray batch on this
# machine, more than running the model on it.

# 0, then +-m * 10^e for m = 1.0, 1.1, .., 9.9 and e = -8 .. 8 (1e-8 .. 9.9e8).
MAGNITUDES = np.concatenate([[0.0], np.ravel(
    np.arange(10, 100)[None, :, None] / 10.0 * 10.0 ** np.arange(-8, 9)[:, None, None]
    * np.array([1.0, -1.0])[None, None, :])])
NEAR_ZERO = np.array([0.0, -0.0, 1e-30, -1e-30, 1e-12, -1e-12, 1e-7, -1e-7, 1e-6, -1e-6, 1e-5,
                      -1e-5])
FAMILIES = ("generic", "grazing", "behind", "camera", "zero")


def rays_from_codes(code: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[n, 8] non-negative integer codes -> one ray per row (float32 o [n, 3], d [n, 3]).

    Column 0 picks the family, 1-3 the origin, 4-6 the direction, 7 a family parameter:
    - generic: o and d from MAGNITUDES (|x| in 1e-8 .. 9.9e8, and exact zeros);
    - grazing: d_z = NEAR_ZERO * max(|d_x|, |d_y|, 1): parallel to the NDC near plane or just off
      it, on either side, at any scale;
    - behind: |o_z| in 1 .. 1e8 on either side: cameras past the near plane z = -near, or far
      behind it;
    - camera: a pinhole ray k (x, y, -1), |x|, |y| <= 3, scaled by k = 10^-8 .. 10^8;
    - zero: a zero-length direction.
    """
    code = np.asarray(code, np.int64)
    family = code[:, 0] % len(FAMILIES)
    vals = MAGNITUDES[code[:, 1:7] % len(MAGNITUDES)]
    o, d = vals[:, :3].copy(), vals[:, 3:].copy()
    aux = code[:, 7]
    g = family == 1
    d[g, 2] = NEAR_ZERO[aux[g] % len(NEAR_ZERO)] * np.maximum(np.abs(d[g, :2]).max(-1), 1.0)
    b = family == 2
    o[b, 2] = np.where(aux[b] % 2, 1.0, -1.0) * 10.0 ** ((aux[b] // 2) % 801 / 100.0)
    c = family == 3
    k = 10.0 ** (aux[c] % 17 - 8)
    ratio = (code[c][:, 4:6] % 601 - 300) / 100.0
    d[c] = k[:, None] * np.column_stack([ratio, -np.ones(c.sum())])
    d[family == 4] = 0.0
    return o.astype(np.float32), d.astype(np.float32)


def ray_batches(max_size: int = 12) -> st.SearchStrategy[tuple[np.ndarray, np.ndarray]]:
    """Batches of 1 .. max_size rays of mixed families (rays_from_codes)."""
    return st.integers(1, max_size).flatmap(
        lambda n: arrays(np.int32, (n, 8), elements=st.integers(0, 2 ** 20))).map(rays_from_codes)


def batch(o, d) -> tuple[np.ndarray, np.ndarray]:
    """An explicit batch for @example (regressions found by these properties)."""
    return np.asarray(o, np.float32), np.asarray(d, np.float32)


# Found by the properties before the fixes (see BENCHMARKS.md, "Issue 6: numerical safety"):
# a grazing NDC ray from an origin past the near plane: |d_s| ~ 5.5e19, |d_s|^2 = Inf, and a zero
# density times an Inf interval made NaN; a camera far behind the near plane: NDC o_z came out
# -2e6 instead of -1 (o_z + t d_z cancelled) and |d_s|^2 overflowed.
GRAZING_PAST_NEAR = batch([[0.0, 0.0, -245949.0]], [[0.0, -9e7, 0.0]])
FAR_BEHIND = batch([[0.0, 0.0, 1e8]], [[1e8, 1e8, 1e-8]])


def assert_contract_outputs(out: dict, where: str) -> None:
    """Finite outputs in their ranges: rgb and opacity in [0, 1] up to float32 rounding of the
    weight sums (1.0000001 was seen for an opaque white ray), depth finite."""
    for key in contract.OUTPUTS:
        value = np.asarray(out[key])
        assert np.all(np.isfinite(value)), f"{where}: non-finite {key}: {value}"
    for key in ("rgb", "opacity"):
        value = np.asarray(out[key])
        assert np.all((value >= 0) & (value <= 1 + 1e-5)), f"{where}: {key} outside [0, 1]: {value}"


def torch_outputs(student: Student, o: np.ndarray, d: np.ndarray) -> dict:
    with torch.inference_mode():
        out = student(torch.from_numpy(o), torch.from_numpy(d))
    return {k: out[k].numpy() for k in contract.OUTPUTS}


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def students() -> dict[tuple[str, str], Student]:
    """Small random-weight students (depth 2, width 32) per (scene kind, head)."""
    return {(kind, head): make_student(make(), head=head, seed=11)
            for kind, make in SCENES.items() for head in ("fourier", "rgb")}


@pytest.fixture(scope="module")
def exported(students, tmp_path_factory) -> dict[str, tuple[Student, NerdfModel]]:
    """The fourier students exported once per module (the real nerdf-export path) and opened."""
    folder = tmp_path_factory.mktemp("numerics")
    out = {}
    for kind in SCENES:
        student = students[kind, "fourier"]
        path = folder / f"{kind}.onnx"
        ox.export_student(student, path, bench=False, n_parity_rays=512)
        out[kind] = (student, NerdfModel.open(path, threads=1))
    return out


# --------------------------------------------------------------------------- torch model


def float32_extremes() -> tuple[np.ndarray, np.ndarray]:
    """Rays at float32's extremes, beyond the 1e8 of the properties."""
    big, tiny = 0.5 * F32_MAX, 1e-38
    o = [[big, -big, big], [0, 0, big], [0, 0, -big], [tiny, tiny, tiny], [0, 0, 0],
         [big, big, -big], [0, 0, 0], [F32_MAX, F32_MAX, F32_MAX]]
    d = [[big, big, -big], [0, 0, -1], [1, 0, 0], [tiny, 0, -tiny], [tiny, tiny, 0],
         [-big, big, big], [big, -big, 0], [-F32_MAX, -F32_MAX, -F32_MAX]]
    return batch(o, d)


# --------------------------------------------------------------------------- runtime pose path


def camera_from_codes(code: np.ndarray) -> Camera:
    """13 integer codes -> a valid Camera: any rotation, translation and principal point with
    |x| in 1e-8 .. 1e8 (or 0), focal lengths 1e-8 .. 1e8, 1..4 x 1..3 pixels."""
    code = np.asarray(code, np.int64)
    q = (code[:4] % 2001 - 1000) / 1000.0
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    c2w = np.eye(4)
    c2w[:3, :3] = quaternion_rotation(q)
    c2w[:3, 3] = MAGNITUDES[code[4:7] % len(MAGNITUDES)]
    fx, fy, cx, cy = MAGNITUDES[code[7:11] % len(MAGNITUDES)]
    return Camera(c2w, abs(fx) or 1e-8, abs(fy) or 1e-8, cx, cy, 1 + code[11] % 4, 1 + code[12] % 3)


# --------------------------------------------------------------------------- the tests, a class per behaviour


class TestTorchModel:
    """The torch student: finite, bounded outputs over extreme rays."""

    @pytest.mark.parametrize("kind", list(SCENES))
    @PROPERTY
    @given(rays=ray_batches())
    @example(rays=GRAZING_PAST_NEAR)
    @example(rays=FAR_BEHIND)
    def test_rayspace_is_finite_and_bounded(self, kind, rays):
        """Model-space rays and depths are finite, |d_s|^2 (the interval length) too; NDC rays start
        on the near plane (o_s z = -1, d_s z = 2 exactly); the numpy twin agrees on finiteness."""
        space = RaySpace(SCENES[kind]())
        o, d = (torch.from_numpy(x) for x in rays)
        o_s, d_s = space(o, d)
        assert torch.isfinite(o_s).all() and torch.isfinite(d_s).all()
        assert torch.isfinite((d_s * d_s).sum(-1)).all()
        assert torch.isfinite(space.t_of_s(o, d, torch.linspace(0, 1, 5))).all()
        if kind == "ndc":
            assert torch.equal(o_s[:, 2], torch.full((len(o),), -1.0))
            assert torch.equal(d_s[:, 2], torch.full((len(o),), 2.0))
            nd = SCENES[kind]().ndc
            o_np, d_np = ndc_rays(*rays, nd["width"], nd["height"], nd["focal"], nd["near"])
            assert np.all(np.isfinite(o_np)) and np.all(np.isfinite(d_np))

    @PROPERTY
    @given(o=arrays(np.int32, 3, elements=st.integers(0, 2 ** 20)),
           ratio=arrays(np.float64, 2, elements=st.floats(-2, 2)), scale=st.integers(-8, 8))
    def test_ndc_depends_on_direction_only(self, o, ratio, scale):
        """NDC rays are invariant to |d| (torch and numpy twins): a ray scaled by 1e-8 .. 1e8 is the
        same ray, so the grazing clamp on d_z must act on the direction, not on its length; t scales as
        1 / |d| (the same world point o + t d)."""
        o = np.clip(MAGNITUDES[o % len(MAGNITUDES)], -1e3, 1e3)[None]  # d_z = -1: t stays O(|o|)
        unit = np.array([[ratio[0], ratio[1], -1.0]])
        scaled = unit * 10.0 ** scale
        space = RaySpace(ndc_scene())
        to = torch.from_numpy
        for a, b in zip(space(to(o), to(unit)), space(to(o), to(scaled))):
            np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=1e-9, atol=1e-9)
        nd = ndc_scene().ndc
        args = nd["width"], nd["height"], nd["focal"], nd["near"]
        for a, b in zip(ndc_rays(o, unit, *args), ndc_rays(o, scaled, *args)):
            np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-9)
        s = torch.linspace(0, 0.9, 4, dtype=torch.float64)
        t_ref = space.t_of_s(to(o), to(unit), s).numpy()
        t_got = space.t_of_s(to(o), to(scaled), s).numpy()
        np.testing.assert_allclose(t_got * 10.0 ** scale, t_ref, rtol=1e-9, atol=1e-9)

    @PROPERTY
    @given(d=arrays(np.float32, 3, elements=st.floats(-1, 1, width=32)).filter(
        lambda v: np.abs(v).max() > 0.1), scale=st.integers(-29, 30))
    def test_sh_direction_encoding_is_scale_free(self, d, scale):
        """The SH block of the encoding sees d_s / |d_s| for any |d_s| from 1e-30 (MIN_DIRECTION:
        below it a direction counts as zero-length) to 1e30; |d|^2 overflows float32 above 1.8e19
        and underflows below 1e-19."""
        d = torch.from_numpy(d)[None]
        s = stratified_s(1, 2, False)
        sh = slice(3 * 5, 3 * 5 + 16)     # after PE(o_s): 3 * (1 + 2 * 2) numbers with n_freqs = 2
        ref = spherical_harmonics(d.double() / d.double().norm(), 4).float()
        got = encode_rays(torch.zeros(1, 3), d * 10.0 ** scale, s, n_freqs=2, n_sh_degrees=4)[:, sh]
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)

    @pytest.mark.parametrize("kind", list(SCENES))
    @PROPERTY
    @given(rays=ray_batches())
    @example(rays=GRAZING_PAST_NEAR)
    @example(rays=FAR_BEHIND)
    def test_student_outputs_finite(self, students, kind, rays):
        """Torch forward of both heads (NeRDF and NeLF) on the same risky batch."""
        for head in ("fourier", "rgb"):
            assert_contract_outputs(torch_outputs(students[kind, head], *rays), f"torch {kind}/{head}")

    @pytest.mark.parametrize("kind", list(SCENES))
    def test_student_float32_extremes(self, students, kind):
        for head in ("fourier", "rgb"):
            out = torch_outputs(students[kind, head], *float32_extremes())
            assert_contract_outputs(out, f"torch {kind}/{head}")


class TestExportedGraph:
    """The exported graph under onnxruntime: finite outputs over extreme rays."""

    @pytest.mark.parametrize("kind", list(SCENES))
    @PROPERTY
    @given(rays=ray_batches())
    @example(rays=GRAZING_PAST_NEAR)
    @example(rays=FAR_BEHIND)
    def test_exported_graph_outputs_finite(self, exported, kind, rays):
        """The ONNX file nerdf-export wrote, run by onnxruntime (CPU, ORT_ENABLE_ALL)."""
        assert_contract_outputs(exported[kind][1].render_rays(*rays), f"onnxruntime {kind}")

    @pytest.mark.parametrize("kind", list(SCENES))
    def test_exported_graph_float32_extremes(self, exported, kind):
        assert_contract_outputs(exported[kind][1].render_rays(*float32_extremes()),
                                f"onnxruntime {kind}")

    @pytest.mark.parametrize("backend", ["torch", "onnxruntime"])
    def test_zero_length_direction_is_handled(self, students, exported, backend):
        """Zero-length directions are rendered, not rejected: in a bounded scene the ray has zero
        extent, so nothing lies in front of it (background, opacity 0); in NDC it is the -z ray."""
        o = np.array([[0.1, 0.2, 3.0], [1e8, 0, 0], [0, 0, 0]], np.float32)
        d = np.zeros_like(o)
        for kind in SCENES:
            if backend == "torch":
                out = torch_outputs(students[kind, "fourier"], o, d)
            else:
                out = exported[kind][1].render_rays(o, d)
            assert_contract_outputs(out, f"{backend} {kind} zero-length")
            if kind == "bounded":
                np.testing.assert_allclose(out["opacity"], 0.0, atol=1e-7)
                np.testing.assert_allclose(out["rgb"], np.broadcast_to(bounded_scene().background,
                                                                       (3, 3)))
            else:   # the same as a ray straight down -z from the same origin (depth aside)
                down = np.tile(np.float32([[0, 0, -1]]), (3, 1))
                ref = torch_outputs(students[kind, "fourier"], o, down)
                np.testing.assert_allclose(out["rgb"], ref["rgb"], atol=1e-4)


class TestRuntimePosePath:
    """Cameras through the runtime: finite renders, overflow refused."""

    @pytest.mark.parametrize("kind", list(SCENES))
    @PROPERTY
    @given(code=arrays(np.int32, 13, elements=st.integers(0, 2 ** 20)))
    def test_runtime_camera_renders_finite(self, exported, kind, code):
        """Any valid Camera (poses and intrinsics from 1e-8 to 1e8) renders finitely end to end,
        through runtime.cameras ray generation and NerdfModel.render_camera."""
        cam = camera_from_codes(code)
        u, v = np.array([0.5, cam.width - 0.5]), np.array([0.5, cam.height - 0.5])
        o, d = rays_for_pixels(cam, u, v)
        assert np.all(np.abs(d) < F32_MAX) and np.all(np.linalg.norm(d, axis=-1) >= 1.0 - 1e-9)
        out = exported[kind][1].render_camera(cam)
        assert out["rgb"].shape == (cam.height, cam.width, 3)
        assert_contract_outputs(out, f"runtime {kind}")

    @pytest.mark.parametrize("field", ["fx", "cx", "translation"])
    def test_camera_whose_rays_overflow_float32_is_rejected(self, field):
        """A finite pose whose rays are not finite in float32 is refused when the Camera is made."""
        c2w = np.eye(4)
        kw = dict(fx=100.0, fy=100.0, cx=2.0, cy=2.0, width=4, height=4)
        if field == "fx":
            kw.update(fx=1e-36, cx=3e3)       # (u - cx) / fx ~ 3e39
        elif field == "cx":
            kw["cx"] = 1e300
        else:
            c2w[0, 3] = 1e39
        with pytest.raises(CameraError, match="float32"):
            Camera(c2w, **kw)
        Camera(np.eye(4), fx=1e-8, fy=1e-8, cx=1e8, cy=-1e8, width=4, height=4)  # 1e16: fine

    def test_render_rays_rejects_non_finite_rays(self, exported):
        model = exported["ndc"][1]
        o = np.zeros((2, 3), np.float32)
        with pytest.raises(ValueError, match="finite"):
            model.render_rays(o, np.array([[0, 0, -1], [np.nan, 0, -1]], np.float32))
        with pytest.raises(ValueError, match="finite"):
            model.render_rays(np.array([[1e39, 0, 0]]), np.array([[0.0, 0, -1]]))  # Inf in float32
