"""Checks of a PlanningSample handed in from outside (the planner's entry): every field's type, shape,
dtype and values, named with what was expected.

`build_sample` makes samples right by construction from a validated Scenario; a sample built by a
caller may not be, and numpy or torch would fail deep inside with a message that names nothing
(an agent type of 99 indexes past the one-hot table, an ego with no valid step divides by nothing).
"""

from __future__ import annotations

import numpy as np

from boxplan.scene.samples import PlanningSample, SampleConfig
from boxplan.scene.scenario import NUM_AGENT_TYPES, MapType

_MAP_TYPES = frozenset(int(t) for t in MapType)
_KINDS = {"f": "float", "b": "bool", "i": "integer"}


class SampleError(ValueError):
    """A PlanningSample field that is not what the planner needs; the message names the field."""


def _fail(name: str, expected: str, got: object) -> None:
    raise SampleError(f"PlanningSample.{name}: expected {expected}, got {got}")


def _shape_text(shape: tuple[int | str, ...]) -> str:
    return "[" + ", ".join(str(d) for d in shape) + "]"


def _array(sample: PlanningSample, name: str, shape: tuple[int | str, ...], kind: str) -> np.ndarray:
    """`sample.name` as an ndarray of `shape` (str entries: any size, named) and dtype kind `kind`
    ('f': real numbers, integers allowed; 'i': integers; 'b': bool)."""
    a = getattr(sample, name)
    expected = f"a {_KINDS[kind]} array of shape {_shape_text(shape)}"
    if not isinstance(a, np.ndarray):
        _fail(name, expected, type(a).__name__)
    if a.ndim != len(shape) or any(isinstance(e, int) and e != g for e, g in zip(shape, a.shape)):
        _fail(name, expected, f"shape {list(a.shape)}")
    allowed = {"f": "fiu", "i": "iu", "b": "b"}[kind]
    if a.dtype.kind not in allowed:
        _fail(name, expected, f"dtype {a.dtype}")
    return a


def _finite_where(name: str, a: np.ndarray, valid: np.ndarray, shape: str) -> None:
    if not np.all(np.isfinite(a[valid])):
        _fail(name, f"{shape} finite where valid", "NaN or inf at a valid step")


def _check_ego(s: PlanningSample, h: int | str) -> int:
    hist = _array(s, "ego_history", (h, 5), "f")
    h = hist.shape[0]
    valid = _array(s, "ego_history_valid", (h,), "b")
    if h == 0 or not valid[-1]:
        _fail("ego_history_valid", f"[{h}] bool, true at t0 (the last step)", "false at t0" if h else "no steps")
    _finite_where("ego_history", hist, valid, f"[{h}, 5]")
    size = _array(s, "ego_size", (2,), "f")
    if not np.all(np.isfinite(size)) or np.any(size <= 0):
        _fail("ego_size", "[2] positive finite (length, width) in m", size.tolist())
    pose = _array(s, "ego_from_world", (3, 3), "f")
    if not np.all(np.isfinite(pose)):
        _fail("ego_from_world", "a finite [3, 3] transform", "NaN or inf")
    return h


def _check_agents(s: PlanningSample, h: int, t: int) -> None:
    hist = _array(s, "agents_history", ("N", h, 5), "f")
    n = hist.shape[0]
    valid = _array(s, "agents_history_valid", (n, h), "b")
    _finite_where("agents_history", hist, valid, f"[{n}, {h}, 5]")
    future = _array(s, "agents_future", (n, t, 5), "f")
    future_valid = _array(s, "agents_future_valid", (n, t), "b")
    _finite_where("agents_future", future, future_valid, f"[{n}, {t}, 5]")
    sizes = _array(s, "agents_size", (n, 2), "f")
    if not np.all(np.isfinite(sizes)) or np.any(sizes <= 0):
        _fail("agents_size", f"[{n}, 2] positive finite (length, width) in m", "a non-positive or non-finite size")
    types = _array(s, "agents_type", (n,), "i")
    if n and (types.min() < 0 or types.max() >= NUM_AGENT_TYPES):
        bad = types[(types < 0) | (types >= NUM_AGENT_TYPES)]
        _fail("agents_type", f"[{n}] AgentType values 0..{NUM_AGENT_TYPES - 1}", f"{int(bad[0])}")
    if not isinstance(s.agent_ids, tuple) or len(s.agent_ids) != n:
        _fail("agent_ids", f"a tuple of {n} ids (one per agent)", f"{type(s.agent_ids).__name__} of {len(s.agent_ids)}")


def _check_map(s: PlanningSample, p: int | str) -> None:
    lines = _array(s, "map_polylines", ("M", p, 2), "f")
    m, p = lines.shape[:2]
    valid = _array(s, "map_valid", (m, p), "b")
    _finite_where("map_polylines", lines, valid, f"[{m}, {p}, 2]")
    types = _array(s, "map_types", (m,), "i")
    unknown = sorted(set(types.tolist()) - _MAP_TYPES)
    if unknown:
        _fail("map_types", f"[{m}] MapType values {sorted(_MAP_TYPES)}", unknown[0])
    if getattr(s, "map_on_route", None) is not None:  # optional: None reads as all false
        _array(s, "map_on_route", (m,), "b")


def check_sample(sample: object, config: SampleConfig | None = None) -> PlanningSample:
    """`sample` itself when every field is as PlanningSample documents it, else SampleError (a
    ValueError) naming the field, the expected shape and what it holds.

    With `config`, the history holds `history_steps + 1` steps, the futures 0 or `future_steps` and
    every map element `map_points` points, as the network trained on them expects.
    """
    if not isinstance(sample, PlanningSample):
        raise SampleError(f"expected a PlanningSample, got {type(sample).__name__}")
    h = config.history_steps + 1 if config is not None else "H"
    h = _check_ego(sample, h)
    expert = _array(sample, "expert_future", ("T", 3), "f")
    t = expert.shape[0]
    if config is not None and t not in (0, config.future_steps):
        _fail("expert_future", f"[0 or {config.future_steps}, 3] (no future, or the config's future_steps)",
              f"shape {list(expert.shape)}")
    expert_valid = _array(sample, "expert_future_valid", (t,), "b")
    _finite_where("expert_future", expert, expert_valid, f"[{t}, 3]")
    _check_agents(sample, h, t)
    _check_map(sample, config.map_points if config is not None else "P")
    return sample
