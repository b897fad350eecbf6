"""An empty batch in gives an empty result out, with every per-plan field of length 0."""

from __future__ import annotations

import numpy as np
import pytest

from boxplan.refine import QPRefiner


@pytest.mark.parametrize("ego_shape", [(0, 5), (5,)], ids=["[0, 5]", "[5] shared"])
def test_an_empty_batch_refines_to_an_empty_result(ego_shape: tuple[int, ...]) -> None:
    refiner = QPRefiner()
    T = refiner.horizon
    raw, ego = np.zeros((0, T, 3)), np.zeros(ego_shape)
    out = refiner.refine(raw, ego)
    assert len(out) == 0 and out.status == [] and out.solver == []
    assert out.positions.shape == (0, T, 2) and out.poses().shape == (0, T, 3)
    for name in ("yaw", "speed", "acceleration", "curvature"):
        assert getattr(out, name).shape == (0, T), name
    assert out.velocity.shape == (0, T, 2) and out.accel_xy.shape == (0, T, 2)
    assert out.ego_state.shape == (0, 5)
    assert all(v.shape == (0,) for v in out.violations.values())
    assert all(v.shape == (0,) for v in out.model_violations.values())
    assert out.solve_time_s.shape == out.iterations.shape == out.solver_status.shape == (0,)
    with pytest.raises(IndexError):
        out.item(0)
    assert raw.shape == (0, T, 3) and not ego.any()  # the inputs are left as they were


def test_a_bad_empty_batch_is_still_refused_by_shape() -> None:
    refiner = QPRefiner()
    with pytest.raises(ValueError, match="raw must have shape"):
        refiner.refine(np.zeros((0, refiner.horizon + 1, 3)), np.zeros((0, 5)))
    with pytest.raises(ValueError, match="ego_state must have shape"):
        refiner.refine(np.zeros((0, refiner.horizon, 3)), np.zeros((1, 5)))
