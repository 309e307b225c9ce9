"""The one definition of what a nerdf model file is, read by export/ (writer) and runtime/ (reader).

A nerdf ONNX graph:
    inputs  ``rays_o`` [N, 3] float32, ``rays_d`` [N, 3] float32 (world space, N dynamic)
    outputs ``rgb`` [N, 3] in [0, 1] (composited over the background), ``depth`` [N] (world units:
            distance along the ray direction for bounded scenes, depth along -z of the LLFF frame
            for NDC scenes), ``opacity`` [N] in [0, 1] (sum of the compositing weights).
Everything scene-specific is folded into the graph as constants. The graph's ``metadata_props``
hold the keys below, each value a JSON document (strings are JSON strings).

The same ``scene`` dictionary (see ``SceneInfo``) is stored in training checkpoints, so a model
file and the checkpoint it came from describe the scene identically.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

from . import checks

FORMAT_VERSION = 1
INPUTS = ("rays_o", "rays_d")
OUTPUTS = ("rgb", "depth", "opacity")
HEADS = ("fourier", "rgb", "nerf")

# metadata_props keys; every value is json.dumps(...) of the documented type.
REQUIRED_METADATA = (
    "nerdf_format_version",  # int
    "head",                  # "fourier" (NeRDF) | "rgb" (NeLF baseline) | "nerf" (teacher MLP)
    "scene",                 # SceneInfo as a dict
    "model",                 # the model config as a dict (depth, width, K, samples, ...)
    "flops_per_ray",         # int, multiply-adds x 2 of the MLP plus elementwise work
    "parity_max_abs",        # float, export-time max |rgb_onnx - rgb_torch|
)


class ContractError(ValueError):
    """A model file or scene description does not follow the contract; the message says where."""


def _number(value: Any, field: str) -> float:
    """A finite float from a scene field (a file's JSON or a checkpoint); ContractError naming
    the field otherwise."""
    return checks.number(value, "", f"scene.{field}", error=ContractError)


def similarity_matrix(value: Any, field: str = "world_from_file",
                      error: type[ValueError] = ContractError) -> list[list[float]]:
    """A 4x4 similarity (s R | t; R a rotation, s > 0) as nested lists of floats.

    The one check of a world_from_file, for the contract (SceneInfo) and for the pose loader
    (runtime.poses, which passes ``error=PoseError``), with the tolerances of runtime.checks:
    the bottom row within BOTTOM_ROW_TOL of 0 0 0 1, the rotation part (divided by the scale)
    within ORTHO_TOL of orthonormal, as for poses. Accepts nested rows (lists, tuples or anything
    with ``tolist()``, e.g. a numpy array); raises ``error`` naming ``field`` otherwise. Pure
    Python: the contract needs no numpy.
    """
    if hasattr(value, "tolist"):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or len(value) != 4 or not all(
            isinstance(row, (list, tuple)) and len(row) == 4 for row in value):
        raise error(f"{field} must be a 4x4 matrix (4 rows of 4 numbers), got {value!r:.80}")
    if any(isinstance(x, float) and not math.isfinite(x) for row in value for x in row):
        raise error(f"{field} has non-finite entries")
    m = [[checks.number(x, "", f"{field}[{r}][{c}]", error) for c, x in enumerate(row)]
         for r, row in enumerate(value)]
    if max(abs(a - b) for a, b in zip(m[3], (0.0, 0.0, 0.0, 1.0))) > checks.BOTTOM_ROW_TOL:
        raise error(f"{field} bottom row must be [0, 0, 0, 1], got {m[3]}")
    a = [row[:3] for row in m[:3]]
    det = (a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
           - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
           + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]))
    if not det > 0:
        raise error(f"{field} must keep handedness (det {det:.4g} <= 0)")
    scale = det ** (1.0 / 3.0)
    for i in range(3):
        for j in range(3):
            dot = sum(a[k][i] * a[k][j] for k in range(3)) / (scale * scale)
            if abs(dot - (1.0 if i == j else 0.0)) > checks.ORTHO_TOL:
                raise error(f"{field} must be a rotation, uniform scale and translation")
    m[3] = [0.0, 0.0, 0.0, 1.0]
    return m


@dataclass
class SceneInfo:
    """How rays of a scene are parameterised; identical in checkpoints and model files.

    Attributes:
        kind: "ndc" (forward-facing, s is NDC depth) or "bounded" (s = (t - near) / (far - near)).
        near, far: for "bounded" the ray-parameter range in world units; for "ndc" the scene's
            depth bounds (informational, NDC always uses the plane z = -1).
        background: [3] colour composited behind the ray (linear 0..1).
        ndc: for "ndc", {"width", "height", "focal", "near"} of the training camera, else None.
        pos_scale: world coordinates are divided by this before positional encoding
            (bounded scenes), so encoded points lie roughly in [-1, 1].
        default_camera: a camera in our JSON schema (runtime.poses), used when a pose file gives
            no intrinsics.
        pose_distribution: statistics of the TRAINING poses (runtime.pose_stats.pose_risk reads them).
        world_from_file: the capture's frame, a 4x4 similarity (rotation, uniform scale,
            translation; nested rows) with x_model = world_from_file @ x_file: what the dataset
            loader applied to the capture's own pose files (LLFF recentring, nerfstudio
            rescaling; the identity for Blender). None when unknown (models and checkpoints
            made before it was recorded, procedural scenes): poses are then in the model's frame.
    """

    kind: str
    near: float
    far: float
    background: list[float]
    ndc: dict | None = None
    pos_scale: float = 1.0
    default_camera: dict | None = None
    pose_distribution: dict = field(default_factory=dict)
    world_from_file: list | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("ndc", "bounded"):
            raise ContractError(f"scene.kind must be 'ndc' or 'bounded', got {self.kind!r}")
        if self.kind == "ndc":
            if not self.ndc or not all(k in self.ndc for k in ("width", "height", "focal", "near")):
                raise ContractError("scene.ndc needs width, height, focal and near for an NDC scene")
        self.near, self.far = _number(self.near, "near"), _number(self.far, "far")
        if not self.far > self.near:
            raise ContractError(f"scene.far ({self.far}) must exceed scene.near ({self.near})")
        if not isinstance(self.background, (list, tuple)) or len(self.background) != 3:
            raise ContractError(f"scene.background must be a list of 3 numbers, got "
                                f"{self.background!r:.60}")
        self.background = [_number(c, "background") for c in self.background]
        self.pos_scale = _number(self.pos_scale, "pos_scale")
        if self.world_from_file is not None:
            self.world_from_file = similarity_matrix(self.world_from_file, "scene.world_from_file")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SceneInfo":
        if not isinstance(data, dict):
            raise ContractError("scene must be a JSON object")
        known = {k: data[k] for k in cls.__dataclass_fields__ if k in data}
        missing = [k for k in ("kind", "near", "far", "background") if k not in data]
        if missing:
            raise ContractError(f"scene is missing {', '.join(missing)}")
        return cls(**known)


def encode_metadata(meta: dict[str, Any]) -> dict[str, str]:
    """Metadata values as JSON strings, ready for onnx ``metadata_props``."""
    missing = [k for k in REQUIRED_METADATA if k not in meta]
    if missing:
        raise ContractError(f"model metadata is missing {', '.join(missing)}")
    return {k: json.dumps(v) for k, v in meta.items()}


def decode_metadata(props: dict[str, str], source: str = "model") -> dict[str, Any]:
    """Parse and check ``metadata_props`` of a model file; raises ContractError naming the key."""
    missing = [k for k in REQUIRED_METADATA if k not in props]
    if missing:
        raise ContractError(f"{source}: not a nerdf model (metadata lacks {', '.join(missing)})")
    meta: dict[str, Any] = {}
    for key, text in props.items():
        try:
            meta[key] = json.loads(text)
        except (TypeError, json.JSONDecodeError) as err:
            raise ContractError(f"{source}: metadata key {key!r} is not valid JSON ({err})") from None
    version = meta["nerdf_format_version"]
    if version != FORMAT_VERSION:
        raise ContractError(f"{source}: nerdf_format_version {version!r} is not supported "
                            f"(this runtime reads {FORMAT_VERSION})")
    if meta["head"] not in HEADS:
        raise ContractError(f"{source}: metadata head {meta['head']!r} is not one of {HEADS}")
    try:
        meta["scene"] = SceneInfo.from_dict(meta["scene"])
    except (ValueError, TypeError) as err:  # TypeError: e.g. a number where a list belongs
        text = str(err) if str(err).startswith("scene") else f"scene: {err}"
        raise ContractError(f"{source}: metadata {text}") from None
    return meta
