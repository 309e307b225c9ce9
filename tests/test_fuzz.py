"""Issue 7 fuzzing: generated pose documents at the pose parser, nerdf-render and POST /render.

Every generated document goes to all three, and their verdicts must agree with one another:

- the parser (runtime/poses.py) returns cameras that are safe to render (finite, orthonormal,
  bounded size, finite float32 corner rays) or raises PoseError naming the file;
- ``nerdf-render`` (its main(), in-process) exits 0 exactly when the parser accepted the file and
  then writes one whole PNG per camera, or exits 2 with one error line naming the file, no
  traceback and no output file;
- a running ``nerdf-serve`` answers exactly the status the parser and the server's limits
  predict (200 with a whole PNG, else a 4xx JSON error), never a 5xx.

The generator aims at what the issue lists: malformed JSON (truncated, deeply nested, not UTF-8,
NaN tokens), wrong types and shapes, non-finite numbers, non-orthonormal rotations, zero or
negative focal lengths, absurd resolutions, empty camera paths, in all four JSON formats, plus
the broad mutations of tests/test_poses.py. The model is opened once (monkeypatched
NerdfModel.open): opening an onnxruntime session takes ~0.3 s here and is not what is fuzzed.
"""

from __future__ import annotations

import contextlib
import http.client
import io
import itertools
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from helpers.pose_documents import random_documents
from helpers.poses import quaternion_rotation
from helpers.serve_client import Server
from nerdf.runtime import serve
from nerdf.runtime.cameras import Camera, rays_for_pixels
from nerdf.runtime.checks import MAX_PIXELS
from nerdf.runtime.cli_render import main as render_main
from nerdf.runtime.images import read_image
from nerdf.runtime.model import NerdfModel
from nerdf.runtime.poses import PoseError, load_poses, parse_camera_dict

# Each document goes to the parser, nerdf-render and /render; NERDF_FUZZ_DOCUMENTS=20000 for a
# longer hunt.
N_DOCUMENTS = int(os.environ.get("NERDF_FUZZ_DOCUMENTS", "1000"))
RENDER_SIZE = ("16", "12")     # nerdf-render --width/--height: frames stay tiny
SERVER_LIMITS = serve.Limits(max_pixels=4096, max_side=512)  # so valid frames stay small too
PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"

# --------------------------------------------------------------------------- strategies

def weighted(*choices: tuple[st.SearchStrategy, int]) -> st.SearchStrategy:
    """One of the strategies, with the given relative weights (st.one_of weighs its distinct
    branches alike, however often one is repeated)."""
    return st.sampled_from([s for s, w in choices for _ in range(w)]).flatmap(lambda s: s)


def rarely(one_in: int) -> st.SearchStrategy:
    """True about once in ``one_in`` draws (last in the list: Hypothesis favours the first)."""
    return st.sampled_from([False] * (one_in - 1) + [True])


NAN, INF = float("nan"), float("inf")
bad_number = st.sampled_from([0, 0.0, -0.0, -1, -1e-9, -400.0, NAN, INF, -INF, 1e308, 1e-320,
                              10**400, -(10**400)])
wrong_type = st.one_of(st.none(), st.booleans(), st.text(max_size=4),
                       st.lists(st.integers(-3, 3), max_size=3),
                       st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))
size_ok = st.integers(1, 48)
size_bad = st.one_of(bad_number, st.sampled_from([16385, 10**6, 10**12, 7.5, 8192.0001]),
                     st.integers(-(10**6), 0))
sizes = weighted((size_ok, 8), (size_bad, 1), (wrong_type, 1))
focal_ok = st.floats(5.0, 200.0)


def value(good: st.SearchStrategy) -> st.SearchStrategy:
    """Mostly a good value, else a bad number or the wrong type."""
    return weighted((good, 10), (bad_number, 1), (wrong_type, 1))


@st.composite
def rotations(draw) -> np.ndarray:
    """A proper rotation from a random unit quaternion."""
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    return quaternion_rotation(q)


@st.composite
def poses(draw, flat: bool = False):
    """A camera-to-world matrix: valid, or broken in one of the ways the parser must catch."""
    m = np.eye(4)
    m[:3, :3] = draw(rotations())
    m[:3, 3] = draw(st.lists(st.floats(-3, 3), min_size=3, max_size=3))
    fault = draw(st.sampled_from(["none"] * 21 + ["scaled", "sheared", "mirrored", "random",
                                              "non-finite", "bottom-row", "far", "shape",
                                              "type"]))
    if fault == "scaled":
        m[:3, draw(st.integers(0, 2))] *= draw(st.sampled_from([0.0, 0.5, 0.998, 1.01, 2.0, 1e6]))
    elif fault == "sheared":
        m[0, 1] += draw(st.sampled_from([0.01, 0.3, 1.0]))
    elif fault == "mirrored":
        m[:3, 0] *= -1.0  # orthonormal, det -1: a reflection, not a rotation
    elif fault == "random":
        m[:3, :3] = np.array(draw(st.lists(st.floats(-2, 2), min_size=9, max_size=9))).reshape(3, 3)
    elif fault == "non-finite":
        m[draw(st.integers(0, 3)), draw(st.integers(0, 3))] = draw(st.sampled_from([NAN, INF, -INF]))
    elif fault == "bottom-row":
        m[3] = draw(st.sampled_from([[0, 0, 0, 0], [0, 0, 1, 1], [0, 0, 0, 2]]))
    elif fault == "far":
        m[:3, 3] = [1e12, 0.0, 0.0]
    rows = m[:3] if draw(st.booleans()) and fault != "bottom-row" else m
    out = rows.reshape(-1).tolist() if flat or draw(st.booleans()) else rows.tolist()
    if fault == "shape":
        out = draw(st.sampled_from([[], [[]], out[:-1], out + [0.0], [out], [[1, 0], [0, 1]],
                                    np.eye(3).tolist(), np.eye(5).tolist()]))
    elif fault == "type":
        out = draw(wrong_type)
    return out


@st.composite
def our_cameras(draw) -> dict:
    """One camera in our schema: any subset of its fields, each valid or not, maybe a stray key."""
    cam = {}
    if not draw(rarely(10)):
        cam["camera_to_world"] = draw(poses())
    if draw(st.booleans()):
        cam["width"] = draw(sizes)
    if draw(st.booleans()):
        cam["height"] = draw(sizes)
    intr = draw(st.sampled_from(["default"] * 3 + ["focal"] * 2 + ["fov"] * 2 + ["both"]))
    if intr in ("focal", "both"):
        for key in draw(st.sampled_from([("fx",), ("fy",), ("fx", "fy"), ("fx", "fy", "cx", "cy")])):
            good = focal_ok if key in ("fx", "fy") else st.floats(-20.0, 60.0)
            cam[key] = draw(value(good))
    if intr in ("fov", "both"):
        cam["fov_y"] = draw(weighted((value(st.floats(1.0, 170.0)), 6),
                                     (st.sampled_from([180, 181, 360]), 1)))
    if draw(rarely(15)):
        cam[draw(st.sampled_from(["fov", "focal", "path", "pose", "name"]))] = draw(wrong_type)
    return cam


camera_lists = st.builds(lambda cams: {"cameras": cams},
                         st.lists(our_cameras(), max_size=3))  # [] is an empty camera path


@st.composite
def camera_path_docs(draw) -> dict:
    """nerfstudio camera_path.json, possibly with no frames or absurd render sizes."""
    frames = [{"camera_to_world": draw(poses(flat=True)),
               "fov": draw(value(st.floats(5.0, 120.0)))}
              for _ in range(draw(st.integers(0, 3)))]
    doc = {"camera_path": frames,
           "render_width": draw(sizes), "render_height": draw(sizes)}
    if draw(rarely(10)):
        doc["camera_type"] = draw(st.sampled_from(["fisheye", "equirectangular", 3]))
    return doc


@st.composite
def transforms_docs(draw) -> dict:
    """Blender (camera_angle_x) or nerfstudio (fl_x, w, h) transforms, maybe with no frames."""
    doc: dict = {"frames": [{"transform_matrix": draw(poses())}
                            for _ in range(draw(st.integers(0, 3)))]}
    if draw(st.booleans()):
        doc["camera_angle_x"] = draw(weighted((value(st.floats(0.1, 2.5)), 6),
                                              (st.just(math.pi), 1)))
    else:
        doc.update(fl_x=draw(value(focal_ok)), fl_y=draw(value(focal_ok)),
                   w=draw(sizes), h=draw(sizes))
    return doc


def _text(doc) -> bytes:
    return json.dumps(doc, allow_nan=True).encode()


@st.composite
def malformed(draw) -> bytes:
    """Bytes that are not a valid JSON document (or barely are)."""
    base = _text(draw(st.one_of(our_cameras(), camera_lists)))
    kind = draw(st.sampled_from(["truncated", "deep", "deep-in-pose", "not-utf8", "garbage",
                                 "trailing", "empty"]))
    if kind == "truncated":
        return base[:draw(st.integers(0, max(0, len(base) - 1)))]
    if kind == "deep":  # deeper than json's recursion limit, under the server's body limit
        depth = draw(st.sampled_from([500, 5000, 30000]))
        return b"[" * depth + b"]" * depth
    if kind == "deep-in-pose":
        depth = draw(st.sampled_from([40, 300]))
        return b'{"camera_to_world": ' + b"[" * depth + b"1" + b"]" * depth + b"}"
    if kind == "not-utf8":
        return base[:5] + b"\xff\xfe" + base[5:]
    if kind == "garbage":
        return draw(st.binary(max_size=40))
    if kind == "trailing":
        return base + b" }"
    return b""


pose_documents = st.one_of(
    st.builds(_text, our_cameras()),
    st.builds(_text, camera_lists),
    st.builds(_text, camera_path_docs()),
    st.builds(_text, transforms_docs()),
    st.builds(_text, random_documents),
    malformed(),
)

# --------------------------------------------------------------------------- oracles


def check_cameras(cams: list, path: Path) -> None:
    """What a renderer needs of accepted cameras."""
    assert cams and all(isinstance(c, Camera) for c in cams), path
    for c in cams:
        assert np.all(np.isfinite(c.c2w)) and 1 <= c.width * c.height <= MAX_PIXELS
        rot = c.c2w[:3, :3]
        assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-3) and np.linalg.det(rot) > 0
        u = np.array([0.0, c.width, 0.0, c.width])
        v = np.array([0.0, 0.0, c.height, c.height])
        o, d = rays_for_pixels(c, u, v)
        assert np.all(np.isfinite(o.astype(np.float32))) and np.all(np.isfinite(d.astype(np.float32)))


def parse_verdict(path: Path, default, **size) -> list | PoseError:
    """The parser's answer: cameras (checked), or the PoseError (which must name the file)."""
    try:
        cams = load_poses(path, default_camera=default, **size)
    except PoseError as err:
        assert str(path) in str(err), str(err)
        assert "\n" not in str(err), str(err)
        return err
    check_cameras(cams, path)
    return cams


def expected_status(body: bytes, default) -> int:
    """The status POST /render must answer for ``body``: what the server's own parsing steps
    and limits decide (its 503 for busy slots cannot happen: requests here come one at a time)."""
    try:
        cam = parse_camera_dict(serve.parse_json_body(body), default, where="request body")
        serve.check_resolution(cam.width, cam.height, SERVER_LIMITS)
    except serve.HTTPError as err:
        return err.status
    except ValueError:
        return 400
    return 200


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    """A tiny exported NDC student with a 32x24 default camera and training-pose statistics."""
    from helpers.scene_infos import ndc_scene
    from helpers.students import make_student
    from nerdf.export.onnx_export import export_student

    path = tmp_path_factory.mktemp("fuzz_model") / "scene.onnx"
    export_student(make_student(ndc_scene()), path, bench=False)
    return path


@pytest.fixture(scope="module")
def fuzz_server(model_file):
    srv = Server(model_file, "--max-pixels", str(SERVER_LIMITS.max_pixels), "--max-side",
                 str(SERVER_LIMITS.max_side), "--max-concurrency", "1", "--queue-timeout", "30",
                 "--quiet")
    yield srv
    assert srv.stop() == 0, srv.lines[-5:]
    assert not any("Traceback" in line for line in srv.lines), srv.lines[-20:]


@pytest.fixture(scope="module")
def opened(model_file):
    return NerdfModel.open(model_file)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


# --------------------------------------------------------------------------- the test


def _post(port: int, body: bytes) -> tuple[int, dict, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    try:
        conn.request("POST", "/render", body=body, headers={"Content-Type": "application/json"})
        resp = conn.getresponse()
        return resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()
    finally:
        conn.close()


_counter = itertools.count()
_seen = {"documents": 0, "accepted": 0, "served": 0}


@pytest.mark.slow
@settings(max_examples=N_DOCUMENTS, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                 HealthCheck.function_scoped_fixture])
@given(body=pose_documents)
# Defects this test found, kept as fixed examples:
@example(body=b"[" * 30000 + b"]" * 30000)  # /render answered 500 (RecursionError)
@example(body=b'{"cameras": [{"camera_to_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], '
              b'[0, 0, 0, 1]], "width": 1, "fx": 1e308}]}')  # --width 16: fx overflowed to inf,
#                                                              a CameraError without the file name
def test_pose_documents_at_parser_render_and_server(body, model_file, opened, fuzz_server,
                                                    workdir, monkeypatch):
    k = next(_counter)
    path = workdir / f"doc_{k:05d}.json"
    path.write_bytes(body)
    default = opened.scene.default_camera

    # 1. the parser, at the file's own size and at the size nerdf-render is asked for
    parse_verdict(path, default)
    verdict = parse_verdict(path, default, width=int(RENDER_SIZE[0]), height=int(RENDER_SIZE[1]))

    # 2. nerdf-render, in-process
    monkeypatch.setattr(NerdfModel, "open", classmethod(lambda cls, *a, **kw: opened))
    out = workdir / f"out_{k:05d}"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = render_main([str(path), "-m", str(model_file), "-o", str(out), "--quiet",
                            "--width", RENDER_SIZE[0], "--height", RENDER_SIZE[1]])
    stderr = err.getvalue()
    assert "Traceback" not in stderr, stderr
    assert code in (0, 2), (code, stderr)
    if isinstance(verdict, PoseError):
        assert code == 2, stderr
        errors = [line for line in stderr.splitlines() if line.startswith("nerdf-render: error:")]
        assert errors == [f"nerdf-render: error: {verdict}"], stderr
        assert not out.exists() or not any(out.iterdir())  # nothing written, not even a temp
    else:
        assert code == 0, stderr
        names = sorted(p.name for p in out.iterdir())
        assert names == [f"frame_{i:05d}.png" for i in range(len(verdict))], names
        for p in out.iterdir():
            assert p.read_bytes().endswith(PNG_IEND), p
        assert read_image(out / names[0]).shape == (12, 16, 3)
        _seen["accepted"] += 1

    # 3. POST /render of the same bytes
    status, headers, data = _post(fuzz_server.port, body)
    assert status < 500, (status, data[:300])
    assert status == expected_status(body, default), (status, data[:300], body[:200])
    if status == 200:
        assert headers["content-type"] == "image/png" and data.endswith(PNG_IEND)
        _seen["served"] += 1
    else:
        assert headers["content-type"] == "application/json" and set(json.loads(data)) == {"error"}
    _seen["documents"] += 1


@pytest.mark.slow  # checks what the slow fuzz test above saw: the same lane
def test_fuzz_reached_both_verdicts():
    """The generator is not degenerate: runs after the fuzz test (file order) and checks that a
    fair share of documents was accepted and served, not only refused."""
    if _seen["documents"] == 0:
        pytest.skip("the fuzz test did not run in this session")
    print(f"\nfuzz: {_seen['documents']} documents, {_seen['accepted']} rendered by nerdf-render, "
          f"{_seen['served']} served with 200")
    assert _seen["documents"] >= N_DOCUMENTS
    assert _seen["accepted"] >= 0.05 * _seen["documents"]
    assert _seen["served"] >= 0.02 * _seen["documents"]
