"""Statistics of the training poses and a risk score for a new pose, numpy only, deterministic.

A model file carries ``pose_distribution(training_c2ws, rig)`` in its scene metadata; a renderer
calls ``pose_risk(dist, c2w)`` to warn about views the student never learned.

The risk is the largest of a few terms, each a distance scaled so that the training pose farthest
from the typical one scores exactly 1 (so every training pose scores <= 1, the typical pose 0, and
the score grows linearly outside):

forward rig (forward-facing captures)
    position  m(p) / m_edge, with m(p) = || diag(1 / s) A (p - mu) ||: A the principal axes of the
              training positions (rows), s their standard deviations floored at 10% of the largest
              (a planar capture would otherwise make any step off its plane infinitely risky);
              m_edge = max(1, max over training poses of m).
    view      angle(v, v_mean) / max(2 deg, max over training poses of that angle), v the viewing
              axis (-z column of c2w).
orbit rig (cameras around a centre c, looking at it)
    radius    | |p - c| - r_mean | / max(5% of r_mean, max over training of the same).
    elevation | e - e_mean | / max(2 deg, max over training), e the angle of p - c above the plane
              perpendicular to "up" (estimate_up: the direction the cameras' x axes avoid).
    azimuth   0 when the training azimuths cover the circle (largest gap <= 45 deg); otherwise the
              angle from the middle of the covered arc over its half width.
    look      angle(v, c - p) / max(5 deg, max over training): how far the view turns off the centre.

``pose_risk`` is max(terms); ``pose_risk_terms`` returns them all (for messages).

What a score means (``risk_level``), calibrated by ``nerdf-bench --suite stability`` (cameras moved
out of the built-in forward scene's capture, ground truth exact; BENCHMARKS.md, issue 6):
    "inside"   risk <= 1: within the spread of the training poses.
    "outside"  1 < risk < RISK_3DB: extrapolating; quality falls off gradually.
    "far"      risk >= RISK_3DB: in the calibration, PSNR had dropped by 3 dB or more against the
               typical pose. Measured (mean of 3 seeds, -3 dB points): NeRDF distilled from the
               exact field at risk 1.98 (2.2x the spread; NeLF 2.25), NeRDF distilled from a
               trained 19 dB NeRF teacher at 2.68 (NeLF 2.80, the teacher itself 2.65). The
               threshold is the sharper model's: the better a model is inside the capture, the
               sooner it loses 3 dB outside it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

RIGS = ("forward", "orbit")
DIST_VERSION = 1
POSITION_STD_FLOOR = 0.10       # of the largest positional std
VIEW_EDGE_FLOOR_DEG = 2.0
RADIUS_EDGE_FLOOR = 0.05        # of the mean radius
ELEVATION_EDGE_FLOOR_DEG = 2.0
LOOK_EDGE_FLOOR_DEG = 5.0
FULL_CIRCLE_GAP_DEG = 45.0
MAX_STORED_POSES = 1000         # c2ws kept in the distribution (evenly subsampled beyond this)
RISK_INSIDE = 1.0               # every training pose scores <= 1 by construction
RISK_3DB = 2.0                  # measured: see the module docstring and BENCHMARKS.md
RISK_LEVELS = ("inside", "outside", "far")


class PoseDistributionError(ValueError):
    """Poses or a stored pose distribution are malformed; the message names the field."""


# --------------------------------------------------------------------------- shared geometry


def _as_c2ws(c2ws: Any) -> np.ndarray:
    try:
        a = np.asarray(c2ws, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise PoseDistributionError(f"c2ws must be a numeric array ({err})") from None
    if a.ndim != 3 or a.shape[1:] not in ((4, 4), (3, 4)) or a.shape[0] < 1:
        raise PoseDistributionError(f"c2ws must have shape [N, 4, 4] or [N, 3, 4], got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise PoseDistributionError("c2ws has non-finite entries")
    return a


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-300)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between unit vectors [..., 3], robust near 0 and 180 degrees."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1)))


def look_at_centre(c2ws: np.ndarray) -> np.ndarray:
    """[3] least-squares point nearest every optical axis of [N, 4, 4] (or [N, 3, 4]) cameras.

    Solves sum_i (I - d_i d_i^T) x = sum_i (I - d_i d_i^T) o_i. Raises ValueError when the axes are
    (nearly) parallel, i.e. the cameras share no centre (a forward-facing capture).
    """
    c2ws = _as_c2ws(c2ws)
    d = _unit(-c2ws[:, :3, 2])
    o = c2ws[:, :3, 3]
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    lhs = proj.sum(0)
    rhs = np.einsum("nij,nj->i", proj, o)
    # The smallest eigenvalue over N is the mean squared sine of the axes' spread about it.
    if np.linalg.eigvalsh(lhs)[0] < 1e-4 * len(c2ws):
        raise ValueError("the cameras' optical axes are (nearly) parallel: no common look-at centre")
    return np.linalg.solve(lhs, rhs)


def estimate_up(c2ws: np.ndarray) -> np.ndarray:
    """[3] unit world "up" of [N, 4, 4] (or [N, 3, 4]) cameras held without roll.

    Upright cameras have their x (right) axes perpendicular to up, so up is the direction least
    seen among the x axes: the eigenvector of sum x_i x_i^T with the smallest eigenvalue, signed
    to agree with the mean y axis. (The mean y axis alone tilts towards the centre when the cameras
    cover part of a circle.) When the x axes barely vary (a forward-facing rig) that direction is
    undetermined and the mean y axis, made perpendicular to the mean x axis, is used instead.
    Raises ValueError when the y axes cancel out.
    """
    c2ws = _as_c2ws(c2ws)
    x, y = c2ws[:, :3, 0], c2ws[:, :3, 1]
    y_mean = y.mean(0)
    if np.linalg.norm(y_mean) < 1e-9:
        raise ValueError("the cameras' up axes cancel out: no common up direction")
    evals, evecs = np.linalg.eigh(x.T @ x / len(x))
    if evals[1] - evals[0] > 0.01:
        up = evecs[:, 0]
    else:
        x_mean = _unit(x.mean(0))
        up = y_mean - (y_mean @ x_mean) * x_mean
    if up @ y_mean < 0:
        up = -up
    return up / np.linalg.norm(up)


def _perpendicular(up: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to ``up`` (the world axis least aligned with it, projected)."""
    axis = np.eye(3)[int(np.argmin(np.abs(up)))]
    v = axis - (axis @ up) * up
    return v / np.linalg.norm(v)


def _fix_signs(axes: np.ndarray) -> np.ndarray:
    """Eigenvectors have arbitrary sign: make each row's largest-magnitude entry positive."""
    idx = np.argmax(np.abs(axes), axis=1)
    return axes * np.sign(axes[np.arange(len(axes)), idx])[:, None]


def _wrap_deg(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


# --------------------------------------------------------------------------- distribution


def pose_distribution(c2ws: np.ndarray, rig: str, max_poses: int = MAX_STORED_POSES) -> dict:
    """Statistics of training poses, as plain JSON-able data.

    Args:
        c2ws: [N, 4, 4] (or [N, 3, 4]) OpenGL camera-to-world matrices of the TRAINING views.
        rig: "forward" (forward-facing capture) or "orbit" (cameras around a centre). An "orbit"
            whose optical axes share no centre (nearly parallel) falls back to "forward"
            statistics, with the reason in "rig_fallback".
        max_poses: at most this many of the poses are kept in "c2ws" (evenly subsampled), so a
            model file can regenerate paths (nerdf-data make-path --model) without the dataset.
    Returns:
        dict with (all rigs) version, rig, count, position_mean [3], position_axes [3][3] (rows,
        by decreasing std), position_std [3], position_scale [3] (floored std), position_edge,
        view_axis_mean [3], view_angle_mean_deg, view_angle_max_deg, view_angle_edge_deg,
        up [3]; and for "orbit" also center [3], radius_mean, radius_std, radius_edge,
        elevation_mean_deg, elevation_std_deg, elevation_edge_deg, azimuth_ref [3],
        azimuth_full, azimuth_center_deg, azimuth_halfwidth_deg, look_angle_max_deg,
        look_angle_edge_deg. The *_edge values are the scales pose_risk divides by. "c2ws" holds
        the kept poses as [M][4][4] row-major lists.
    """
    if rig not in RIGS:
        raise PoseDistributionError(f"rig must be one of {RIGS}, got {rig!r}")
    c2ws = _as_c2ws(c2ws)
    pos = c2ws[:, :3, 3]
    view = _unit(-c2ws[:, :3, 2])

    mu = pos.mean(0)
    cov = np.cov(pos.T, bias=True) if len(pos) > 1 else np.zeros((3, 3))
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1]
    axes = _fix_signs(evecs[:, order].T)
    std = np.sqrt(np.clip(evals[order], 0.0, None))
    abs_floor = 1e-6 * (1.0 + float(np.linalg.norm(mu)))
    scale = np.maximum(std, max(POSITION_STD_FLOOR * float(std[0]), abs_floor))
    m_train = np.linalg.norm(((pos - mu) @ axes.T) / scale, axis=1)

    v_mean = view.mean(0)
    v_mean = v_mean / np.linalg.norm(v_mean) if np.linalg.norm(v_mean) > 1e-9 else view[0]
    view_angles = _angle_deg(view, v_mean[None])
    try:
        up = estimate_up(c2ws)
    except ValueError:
        up = c2ws[0, :3, 1]

    dist: dict[str, Any] = {
        "version": DIST_VERSION,
        "rig": rig,
        "count": int(len(c2ws)),
        "position_mean": mu.tolist(),
        "position_axes": axes.tolist(),
        "position_std": std.tolist(),
        "position_scale": scale.tolist(),
        "position_edge": max(1.0, float(m_train.max())),
        "view_axis_mean": v_mean.tolist(),
        "view_angle_mean_deg": float(view_angles.mean()),
        "view_angle_max_deg": float(view_angles.max()),
        "view_angle_edge_deg": max(VIEW_EDGE_FLOOR_DEG, float(view_angles.max())),
        "up": up.tolist(),
    }
    if rig == "orbit":
        try:
            centre = look_at_centre(c2ws)
        except ValueError as err:
            # Risk is still meaningful with the forward terms; failing here would lose a model
            # at the end of training over a statistic.
            dist["rig"] = "forward"
            dist["rig_fallback"] = f"orbit requested but {err}"
        else:
            dist.update(_orbit_stats(pos, view, centre, up))
    keep = np.unique(np.linspace(0, len(c2ws) - 1, min(len(c2ws), max(1, int(max_poses))))
                     .round().astype(int))
    full = np.zeros((len(c2ws), 4, 4))
    full[:, :3, :] = c2ws[:, :3, :]
    full[:, 3, 3] = 1.0
    dist["c2ws"] = full[keep].tolist()
    return dist


def _spherical(pos: np.ndarray, centre: np.ndarray, up: np.ndarray, ref: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Radius, elevation (deg) and azimuth (deg) of positions [N, 3] about ``centre``."""
    rel = pos - centre
    r = np.linalg.norm(rel, axis=-1)
    height = rel @ up
    elev = np.degrees(np.arctan2(height, np.linalg.norm(rel - height[..., None] * up, axis=-1)))
    az = np.degrees(np.arctan2(rel @ np.cross(up, ref), rel @ ref))
    return r, elev, az


def _orbit_stats(pos: np.ndarray, view: np.ndarray, centre: np.ndarray, up: np.ndarray) -> dict:
    ref = _perpendicular(up)
    r, elev, az = _spherical(pos, centre, up, ref)
    r_mean, e_mean = float(r.mean()), float(elev.mean())
    look = _angle_deg(view, _unit(centre - pos))

    # Azimuth coverage: the complement of the largest gap between sorted training azimuths.
    s = np.sort(az)
    gaps = np.diff(np.concatenate([s, [s[0] + 360.0]]))
    g = int(np.argmax(gaps))
    largest = float(gaps[g])
    arc_start = float(s[(g + 1) % len(s)])         # the arc runs from the gap's end ...
    halfwidth = 0.5 * (360.0 - largest)            # ... counter-clockwise around to its start
    return {
        "center": centre.tolist(),
        "radius_mean": r_mean,
        "radius_std": float(r.std()),
        "radius_edge": max(RADIUS_EDGE_FLOOR * r_mean, float(np.abs(r - r_mean).max()), 1e-12),
        "elevation_mean_deg": e_mean,
        "elevation_std_deg": float(elev.std()),
        "elevation_edge_deg": max(ELEVATION_EDGE_FLOOR_DEG, float(np.abs(elev - e_mean).max())),
        "azimuth_ref": ref.tolist(),
        "azimuth_full": bool(largest <= FULL_CIRCLE_GAP_DEG),
        "azimuth_center_deg": float(_wrap_deg(arc_start + halfwidth)),
        "azimuth_halfwidth_deg": max(halfwidth, 1e-6),
        "look_angle_max_deg": float(look.max()),
        "look_angle_edge_deg": max(LOOK_EDGE_FLOOR_DEG, float(look.max())),
    }


# --------------------------------------------------------------------------- risk


def _field(dist: dict, key: str, shape: tuple[int, ...] = ()) -> np.ndarray:
    if key not in dist:
        raise PoseDistributionError(f"pose_distribution: {key} is missing")
    try:
        a = np.asarray(dist[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise PoseDistributionError(f"pose_distribution: {key} must be numeric") from None
    if a.shape != shape:
        raise PoseDistributionError(f"pose_distribution: {key} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise PoseDistributionError(f"pose_distribution: {key} has non-finite entries")
    return a


def _positive_field(dist: dict, key: str) -> float:
    x = float(_field(dist, key))
    if x <= 0:
        raise PoseDistributionError(f"pose_distribution: {key} must be positive, got {x}")
    return x


def pose_risk_terms(dist: dict, c2w: Any) -> dict[str, float]:
    """The individual risk terms (see the module docstring) of one pose.

    Args:
        dist: a pose_distribution() result (e.g. from a model's metadata).
        c2w: [4, 4] or [3, 4] camera-to-world matrix (or a Camera).
    Returns:
        {"position": ..., "view": ...} for forward rigs,
        {"radius", "elevation", "azimuth", "look"} for orbit rigs.
    """
    if not isinstance(dist, dict):
        raise PoseDistributionError("pose_distribution must be a JSON object")
    if dist.get("version") != DIST_VERSION:
        raise PoseDistributionError(f"pose_distribution: version {dist.get('version')!r} is not "
                                    f"supported (expected {DIST_VERSION})")
    rig = dist.get("rig")
    if rig not in RIGS:
        raise PoseDistributionError(f"pose_distribution: rig must be one of {RIGS}, got {rig!r}")
    m = _as_c2ws(np.asarray(getattr(c2w, "c2w", c2w), dtype=np.float64)[None])[0]
    p = m[:3, 3]
    v = _unit(-m[:3, 2])

    if rig == "forward":
        mu = _field(dist, "position_mean", (3,))
        axes = _field(dist, "position_axes", (3, 3))
        scale = _field(dist, "position_scale", (3,))
        if np.any(scale <= 0):
            raise PoseDistributionError("pose_distribution: position_scale must be positive")
        maha = float(np.linalg.norm(axes @ (p - mu) / scale))
        v_mean = _unit(_field(dist, "view_axis_mean", (3,)))
        angle = float(_angle_deg(v, v_mean))
        return {"position": maha / _positive_field(dist, "position_edge"),
                "view": angle / _positive_field(dist, "view_angle_edge_deg")}

    centre = _field(dist, "center", (3,))
    up = _unit(_field(dist, "up", (3,)))
    ref = _unit(_field(dist, "azimuth_ref", (3,)))
    r, elev, az = _spherical(p[None], centre, up, ref)
    terms = {
        "radius": abs(float(r[0]) - float(_field(dist, "radius_mean")))
        / _positive_field(dist, "radius_edge"),
        "elevation": abs(float(elev[0]) - float(_field(dist, "elevation_mean_deg")))
        / _positive_field(dist, "elevation_edge_deg"),
    }
    if bool(dist.get("azimuth_full", False)):
        terms["azimuth"] = 0.0
    else:
        off = abs(float(_wrap_deg(float(az[0]) - float(_field(dist, "azimuth_center_deg")))))
        terms["azimuth"] = off / _positive_field(dist, "azimuth_halfwidth_deg")
    to_centre = centre - p
    look = float(_angle_deg(v, _unit(to_centre))) if np.linalg.norm(to_centre) > 1e-12 else 180.0
    terms["look"] = look / _positive_field(dist, "look_angle_edge_deg")
    return terms


def pose_risk(dist: dict, c2w: Any) -> float:
    """Scalar risk of rendering pose ``c2w`` with a model trained on ``dist``'s poses.

    0 at the typical training pose, <= 1 for every training pose (1 at the edge of their spread),
    growing linearly with distance outside; the max of pose_risk_terms (module docstring).

    Args:
        dist: a pose_distribution() result.
        c2w: [4, 4] or [3, 4] camera-to-world matrix (or a Camera).
    """
    return float(max(pose_risk_terms(dist, c2w).values()))


def risk_level(risk: float) -> str:
    """"inside" / "outside" / "far" for a pose_risk value (thresholds in the module docstring)."""
    if not risk < RISK_3DB:        # NaN counts as far
        return "far"
    return "inside" if risk <= RISK_INSIDE else "outside"
