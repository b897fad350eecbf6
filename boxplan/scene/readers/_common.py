"""Helpers shared by the readers: default box sizes, numeric and point conversion, folders that stay
inside a source, masked differencing, sizes."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from boxplan.scene.frames import wrap_angle
from boxplan.scene.scenario import AgentType, ScenarioError

# Default (length, width) in metres per agent type, for sources without box sizes (Argoverse 2
# motion forecasting) or tracks whose sizes are missing. Rounded medians of the cuboids in the
# shared nuScenes-mini (ScenarioNet) and Argoverse 2 sensor logs: cars 4.2-4.6 x 1.9-2.0, trucks
# 5.9-9.6 x 2.3-3.0, rigid buses 11.1 x 2.9, trailers 6.8-7.9 x 2.3-2.6, adults 0.7 x 0.7,
# bicycles 1.6-1.8 x 0.55, motorcycles 1.8-2.1 x 0.6-0.7, cones 0.4 x 0.4, barriers 0.66 x 2.05.
DEFAULT_AGENT_SIZES: dict[AgentType, tuple[float, float]] = {
    AgentType.UNKNOWN: (1.0, 1.0),
    AgentType.CAR: (4.5, 1.9),
    AgentType.TRUCK: (7.5, 2.6),
    AgentType.BUS: (11.0, 2.9),
    AgentType.TRAILER: (7.5, 2.5),
    AgentType.CONSTRUCTION_VEHICLE: (6.0, 2.7),
    AgentType.PEDESTRIAN: (0.7, 0.7),
    AgentType.BICYCLE: (1.7, 0.6),
    AgentType.MOTORCYCLE: (2.0, 0.7),
    AgentType.TRAFFIC_CONE: (0.4, 0.4),
    AgentType.BARRIER: (0.6, 2.0),
    AgentType.STATIC_OBJECT: (1.0, 1.0),
}


def default_sizes(types: np.ndarray) -> np.ndarray:
    """[N] int64 AgentType -> [N, 2] float64 (length, width) from `DEFAULT_AGENT_SIZES`."""
    table = np.array([DEFAULT_AGENT_SIZES[AgentType(i)] for i in range(len(AgentType))], dtype=np.float64)
    return table[np.asarray(types, dtype=np.int64)].reshape(-1, 2)


def _not_real(a: np.ndarray) -> str | None:
    """What in `a` is not a real number (text, complex, another object), or None when all are."""
    kind = a.dtype.kind
    if kind in "biuf":
        return None
    if kind == "c":
        return "complex numbers (their imaginary part would be lost)"
    if kind in "US":
        return f"text {a.ravel()[0].item()!r}" if a.size else "text"
    if kind != "O":
        return f"{a.dtype} values"
    for v in a.ravel():
        if v is None or (isinstance(v, numbers.Real) and not isinstance(v, (str, bytes))):
            continue  # None reads as NaN, as numpy reads it: a missing value
        if isinstance(v, (str, bytes)):
            return f"text {v!r}"
        if isinstance(v, numbers.Complex):
            return "complex numbers (their imaginary part would be lost)"
        return f"a {type(v).__name__}"
    return None


def real_array(value: object, where: str, expected: str) -> np.ndarray:
    """`value` as a float64 array, or ScenarioError naming `where` and `expected`.

    numpy alone would read the text "1.5" as a number, drop the imaginary part of complex values and
    fail on other text with a message that names neither the file nor the field.
    """
    try:
        a = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nesting
        raise ScenarioError(f"{where}: expected {expected}, got ragged or unconvertible data") from exc
    bad = _not_real(a)
    if bad is not None:
        raise ScenarioError(f"{where}: expected {expected}, got {bad}")
    return a.astype(np.float64)


def real_number(value: object, where: str, low: float | None = None) -> float:
    """`value` as one finite float of at least `low`, or ScenarioError naming `where`."""
    bound = f" >= {low:g}" if low is not None else ""
    expected = f"a finite number{bound}"
    a = real_array(value, where, expected)
    if a.shape != () or not math.isfinite(float(a)) or (low is not None and float(a) < low):
        got = f"shape {list(a.shape)}" if a.shape != () else repr(float(a))
        raise ScenarioError(f"{where}: expected {expected}, got {got}")
    return float(a)


def points_xy(value: object, where: str) -> np.ndarray:
    """A point list or array [P, >=2] -> [P, 2] float64 (z and extra columns dropped)."""
    a = real_array(value, where, "points of shape [P, 2] or [P, 3]")
    if a.size == 0:
        return np.zeros((0, 2))
    if a.ndim == 1 and a.shape[0] in (2, 3):  # a single point
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] < 2:
        raise ScenarioError(f"{where}: expected points of shape [P, 2] or [P, 3], got shape {a.shape}")
    return np.ascontiguousarray(a[:, :2])


def link_outside(path: Path, root: Path, what: str = "source folder") -> str | None:
    """Why `path` is refused when it resolves outside `root` (a link out of the source), else None."""
    target = path.resolve()
    if target.is_relative_to(root):
        return None
    return f"{path}: a link to {target}, outside the {what} {root}; refused"


def sub_folders(folder: Path, root: Path, seen: set[Path]) -> list[Path]:
    """The sub-folders of `folder` to search, in sorted order, for a source whose resolved root is `root`.

    A sub-folder that is a link leading outside the source is refused (ScenarioError), as a database
    index that points outside its folder is; one reached before through another link is skipped
    (`seen`: the resolved folders searched so far, the root among them), so a link back up cannot loop.
    """
    out = []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        refusal = link_outside(sub, root)
        if refusal is not None:
            raise ScenarioError(refusal)
        target = sub.resolve()
        if target not in seen:
            seen.add(target)
            out.append(sub)
    return out


def closed_outline(polygon: np.ndarray) -> np.ndarray:
    """Polygon [Q, 2] -> its outline [Q + 1, 2] ending at its first point (unchanged if already closed)."""
    if len(polygon) and not np.array_equal(polygon[0], polygon[-1]):
        return np.concatenate([polygon, polygon[:1]], axis=0)
    return polygon


def resample_polyline(points: np.ndarray, n: int) -> np.ndarray:
    """Polyline [P, 2] -> [n, 2] at equal arc-length fractions (endpoints kept)."""
    if len(points) == 1:
        return np.repeat(points, n, axis=0)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(points[:1], n, axis=0)
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, points[:, 0]), np.interp(q, s, points[:, 1])], axis=1)


def masked_velocity(positions: np.ndarray, valid: np.ndarray, dt: float) -> np.ndarray:
    """Velocities by differencing positions along time, using valid steps only.

    positions: [N, T, 2]; valid: [N, T] bool; dt: step in seconds. Returns [N, T, 2]: central
    differences where both neighbours are valid, one-sided where one is, zero at isolated steps and
    wherever the step itself is invalid (so invalid data never leaks into valid steps).
    """
    pos = np.where(valid[..., None], positions, 0.0)
    v = np.zeros_like(pos)
    prev_ok = np.zeros_like(valid)
    next_ok = np.zeros_like(valid)
    prev_ok[:, 1:] = valid[:, 1:] & valid[:, :-1]
    next_ok[:, :-1] = valid[:, :-1] & valid[:, 1:]
    fwd = np.zeros_like(pos)
    fwd[:, :-1] = (pos[:, 1:] - pos[:, :-1]) / dt
    bwd = np.zeros_like(pos)
    bwd[:, 1:] = (pos[:, 1:] - pos[:, :-1]) / dt
    both = prev_ok & next_ok
    v[both] = 0.5 * (fwd[both] + bwd[both])
    only_next = next_ok & ~prev_ok
    v[only_next] = fwd[only_next]
    only_prev = prev_ok & ~next_ok
    v[only_prev] = bwd[only_prev]
    return v


def median_sizes(lengths: np.ndarray, widths: np.ndarray, valid: np.ndarray, types: np.ndarray) -> np.ndarray:
    """Per-track median box size over valid steps with positive finite values.

    lengths, widths: [N, T]; valid: [N, T] bool; types: [N] AgentType. Returns [N, 2] (length,
    width); a track with no usable size at any valid step gets `DEFAULT_AGENT_SIZES` of its type.
    """
    out = default_sizes(types)
    for k, a in enumerate((lengths, widths)):
        usable = valid & np.isfinite(a) & (a > 0)
        masked = np.where(usable, a, np.nan)
        has = usable.any(axis=1)
        if has.any():
            out[has, k] = np.nanmedian(masked[has], axis=1)
    return out


def mark_nonfinite_invalid(states: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Clear `valid` where a state has NaN/inf and zero every invalid state.

    states: [..., T, 5]; valid: [..., T] bool. Returns (states, valid, number of valid steps that
    had non-finite values). Documented fallback for NaN positions at valid steps: those steps
    become invalid rather than failing the whole scenario.
    """
    finite = np.isfinite(states).all(axis=-1)
    bad = int(np.count_nonzero(valid & ~finite))
    valid = valid & finite
    states = np.where(valid[..., None], states, 0.0)
    states[..., 2] = wrap_angle(states[..., 2])
    return states, valid, bad


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Unit quaternions [..., 4] (qw, qx, qy, qz) -> rotation matrices [..., 3, 3]."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def rotation_yaw(r: np.ndarray) -> np.ndarray:
    """Yaw [...] of rotations [..., 3, 3]: heading of the rotated x axis projected on the ground plane."""
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def str_tuple(values: object) -> tuple[str, ...]:
    """A list/array of ids (or None) -> tuple of str."""
    if values is None:
        return ()
    if isinstance(values, (str, bytes, int, np.integer)):
        return (str(values),)
    if isinstance(values, Sequence) or isinstance(values, np.ndarray):
        return tuple(str(v) for v in values)
    return ()
