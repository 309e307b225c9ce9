"""Pose documents for tests, in every format runtime.poses reads: cameras with exactly
representable intrinsics, our own JSON (one camera or a list), Blender and nerfstudio transforms,
a nerfstudio camera path and LLFF rows; and ``random_documents``, a hypothesis strategy of
valid documents mutated at random plus arbitrary JSON, for the parser's property tests."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

from helpers.poses import rotation
from nerdf.runtime.cameras import Camera
from nerdf.runtime.poses import camera_to_json


def random_c2w(rng: np.random.Generator) -> np.ndarray:
    c2w = np.eye(4)
    c2w[:3, :3] = rotation(rng.normal(size=3), rng.uniform(0, np.pi))
    c2w[:3, 3] = rng.uniform(-3, 3, 3)
    return c2w


def known_cameras(n=4, plain=True, width=320, height=240, seed=0) -> list[Camera]:
    """Cameras with exactly representable intrinsics; plain = centred with square pixels."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        f = 250.0 + 10 * i
        if plain:
            out.append(Camera(random_c2w(rng), f, f, width / 2, height / 2, width, height, f"c{i}"))
        else:
            out.append(Camera(random_c2w(rng), f, f * 1.25, width / 2 + 3.5, height / 2 - 2.25,
                              width, height, f"c{i}"))
    return out


def ours_single(cam: Camera) -> dict:
    return camera_to_json(cam)


def ours_list(cams) -> dict:
    return {"cameras": [camera_to_json(c) for c in cams], "fps": 24}


def blender_doc(cams, with_size=True) -> dict:
    cam = cams[0]
    doc = {"camera_angle_x": 2 * math.atan(0.5 * cam.width / cam.fx),
           "frames": [{"file_path": f"./train/r_{i}", "rotation": 0.01,
                       "transform_matrix": c.c2w.tolist()} for i, c in enumerate(cams)]}
    if with_size:
        doc.update(w=cam.width, h=cam.height)
    return doc


def nerfstudio_doc(cams, per_frame=False) -> dict:
    def intr(c):
        return {"fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy, "w": c.width, "h": c.height}
    if per_frame:
        frames = [{"file_path": f"images/{i}.png", "transform_matrix": c.c2w.tolist(), **intr(c)}
                  for i, c in enumerate(cams)]
        return {"camera_model": "OPENCV", "frames": frames}
    frames = [{"file_path": f"images/{i}.png", "transform_matrix": c.c2w.tolist()}
              for i, c in enumerate(cams)]
    return {"camera_model": "OPENCV", "k1": 0.0, **intr(cams[0]), "frames": frames}


def camera_path_doc(cams) -> dict:
    cam = cams[0]
    return {
        "camera_type": "perspective", "render_width": cam.width, "render_height": cam.height,
        "fps": 30, "seconds": len(cams) / 30,
        "camera_path": [{"camera_to_world": c.c2w.reshape(-1).tolist(),
                         "fov": math.degrees(2 * math.atan(0.5 * c.height / c.fy)),
                         "aspect": c.width / c.height} for c in cams],
    }


def llff_array(cams) -> np.ndarray:
    rows = []
    for c in cams:
        m = np.zeros((3, 5))
        # OpenGL [right, up, back] -> LLFF [down, right, back]
        m[:, 0], m[:, 1], m[:, 2] = -c.c2w[:3, 1], c.c2w[:3, 0], c.c2w[:3, 2]
        m[:, 3] = c.c2w[:3, 3]
        m[:, 4] = [c.height, c.width, c.fx]
        rows.append(np.concatenate([m.reshape(-1), [2.0, 50.0]]))
    return np.stack(rows)


def pose_file(tmp_path: Path, n: int = 3, name: str = "path.json", offset: float = 0.0,
              **extra) -> Path:
    """A camera path in our JSON format: ``n`` identity-rotation cameras 0.03 apart along x
    (from ``offset``), each with the ``extra`` keys."""
    cams = []
    for k in range(n):
        c2w = np.eye(4)
        c2w[:3, 3] = [0.03 * k + offset, 0.0, 0.0]
        cams.append({"camera_to_world": c2w.tolist(), **extra})
    path = tmp_path / name
    path.write_text(json.dumps({"cameras": cams}))
    return path


# --------------------------------------------------------------------------- random documents


json_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5),
    st.sampled_from([0, 1, -1, 1e-30, 1e30, 16385, 4, 0.5, 400, 90.0, 10**30]),
)
json_value = st.recursive(json_leaf, lambda inner: st.one_of(
    st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=6), inner, max_size=5)),
    max_leaves=20)
KEYS = ["camera_to_world", "fx", "fy", "cx", "cy", "fov_y", "width", "height", "cameras",
        "frames", "transform_matrix", "camera_angle_x", "fl_x", "w", "h", "camera_path", "fov",
        "render_width", "render_height", "camera_type", "aspect", "nerdf_intrinsics", "name"]
matrix_like = st.one_of(
    st.lists(st.lists(st.floats(-2, 2), min_size=3, max_size=5), min_size=2, max_size=5),
    st.lists(st.floats(allow_nan=True), min_size=11, max_size=17),
    # builds (not just): documents are mutated in place, so each draw needs a fresh object
    st.builds(lambda: np.eye(4).tolist()), st.builds(lambda: np.eye(4).reshape(-1).tolist()),
)


def _valid_docs():
    cams = known_cameras(3, plain=False)
    plain = known_cameras(3)
    return [ours_single(cams[0]), ours_list(cams), blender_doc(plain), nerfstudio_doc(cams),
            nerfstudio_doc(cams, True), camera_path_doc(plain)]


VALID_DOCS = _valid_docs()


def _paths(doc, prefix=()):
    """Every (key path) inside a document, for mutation."""
    out = [prefix] if prefix else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:3]):
            out += _paths(v, prefix + (i,))
    return out


@st.composite
def mutated_documents(draw):
    """A valid document of some format with a few values replaced, removed or added."""
    doc = json.loads(json.dumps(VALID_DOCS[draw(st.integers(0, len(VALID_DOCS) - 1))]))
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(doc)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        action = draw(st.sampled_from(["replace", "matrix", "delete", "add"]))
        if action == "delete":
            parent.pop(path[-1])
        elif action == "add" and isinstance(parent, dict):
            parent[draw(st.sampled_from(KEYS))] = draw(json_value)
        elif action == "matrix":
            parent[path[-1]] = draw(matrix_like)
        else:
            parent[path[-1]] = draw(json_value)
    return doc


random_documents = st.one_of(
    mutated_documents(),
    st.dictionaries(st.sampled_from(KEYS), st.one_of(json_value, matrix_like), max_size=6),
    json_value,
)
