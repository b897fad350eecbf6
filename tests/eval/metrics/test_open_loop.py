"""Open-loop metrics: shifted and rotated copies with known errors, scores worked by hand, invariance."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.eval.metrics import open_loop_metrics
from tests.eval.metrics.scenes import circle, straight

EXPERT = straight(8.0, 80, heading=0.4, origin=(3.0, -1.0), t0=0.1)  # poses at 0.1 .. 8.0 s


@pytest.mark.parametrize("d", [0.0, 0.5, 2.0, 5.9])
def test_copy_shifted_by_d_has_ade_fde_d_and_no_heading_error(d: float) -> None:
    shifted = EXPERT.copy()
    shifted[:, :2] += d * np.array([math.cos(1.1), math.sin(1.1)])
    r = open_loop_metrics(shifted, EXPERT)
    np.testing.assert_allclose(r.ade, d, atol=1e-9)
    np.testing.assert_allclose(r.fde, d, atol=1e-9)
    np.testing.assert_allclose(r.ahe, 0.0, atol=1e-12)
    np.testing.assert_allclose(r.fhe, 0.0, atol=1e-12)
    # ADE, FDE scores 1 - d / 8; heading scores 1; no miss (d <= 6 m): OLS = (2 (1 - d/8) + 4) / 6
    assert r.ade_score == pytest.approx(1 - d / 8)
    assert r.score == pytest.approx((2 * (1 - d / 8) + 4) / 6)
    assert r.miss_rate.tolist() == [0.0, 0.0, 0.0] and r.miss_score == 1.0


def test_the_expert_itself_scores_one() -> None:
    assert open_loop_metrics(EXPERT, EXPERT).score == pytest.approx(1.0)


def test_a_miss_at_one_horizon_zeroes_the_score() -> None:
    shifted = EXPERT.copy()
    shifted[:, 1] += 7.0  # 7 m > 6 m (3 s) but < 8 m (5 s) and 16 m (8 s)
    r = open_loop_metrics(shifted, EXPERT)
    assert r.miss_rate.tolist() == [1.0, 0.0, 0.0]
    assert r.miss_score == 0.0 and r.score == 0.0
    assert r.ade_score == pytest.approx(1 - 7 / 8)  # the sub-scores are still reported


def test_heading_error_scores() -> None:
    turned = EXPERT.copy()
    turned[:, 2] += 0.4
    r = open_loop_metrics(turned, EXPERT)
    np.testing.assert_allclose(r.ahe, 0.4, atol=1e-12)
    assert r.ahe_score == pytest.approx(0.5) and r.fhe_score == pytest.approx(0.5)
    assert r.score == pytest.approx((1 + 2 * 0.5 + 1 + 2 * 0.5) / 6)  # = 2 / 3
    wrapped = EXPERT.copy()
    wrapped[:, 2] = np.angle(np.exp(1j * (wrapped[:, 2] + 2 * math.pi - 0.1)))  # -0.1 rad, wrapped
    np.testing.assert_allclose(open_loop_metrics(wrapped, EXPERT).ahe, 0.1, atol=1e-9)


def test_errors_growing_in_time_per_horizon() -> None:
    # a plan lagging 1 m per second: displacement k m at the k-th second
    lag = EXPERT.copy()
    t = 0.1 * np.arange(1, 81)
    lag[:, 0] -= t * math.cos(0.4)
    lag[:, 1] -= t * math.sin(0.4)
    r = open_loop_metrics(lag, EXPERT)
    np.testing.assert_allclose(r.displacement[0], np.arange(1, 9), atol=1e-9)
    np.testing.assert_allclose(r.ade[0], [2.0, 3.0, 4.5])  # means of 1..3, 1..5, 1..8
    np.testing.assert_allclose(r.fde[0], [3.0, 5.0, 8.0])
    assert r.ade_value == pytest.approx((2.0 + 3.0 + 4.5) / 3)
    assert r.fde_value == pytest.approx(16.0 / 3)


def test_frames_and_miss_rate_share() -> None:
    # 10 frames, 3 of them 7 m off: miss share 0.3 at 3 s is still allowed; 4 of them is not
    frames = np.repeat(EXPERT[None], 10, axis=0)
    for bad, miss in ((3, 1.0), (4, 0.0)):
        plans = frames.copy()
        plans[:bad, :, 1] += 7.0
        r = open_loop_metrics(plans, frames)
        assert r.miss_rate[0] == pytest.approx(bad / 10) and r.miss_score == miss
        assert r.ade.shape == (10, 3)


def test_batched_scenarios_and_short_plans() -> None:
    plans = np.stack([np.stack([EXPERT, EXPERT]), np.stack([EXPERT + [0, 1, 0], EXPERT])])  # [2, 2, 80, 3]
    r = open_loop_metrics(plans, np.stack([np.stack([EXPERT, EXPERT])] * 2))
    assert r.score.shape == (2,) and r.score[0] == pytest.approx(1.0)
    assert r.ade_value[1] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="steps"):
        open_loop_metrics(EXPERT[:60], EXPERT[:60])


@settings(max_examples=40, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-500, 500), st.floats(-500, 500), st.floats(0.0, 3.0))
def test_open_loop_invariant_to_rigid_transform_of_both(rotation: float, dx: float, dy: float, wobble: float) -> None:
    plan = circle(25.0, 6.0, 81)[1:]
    plan[:, 1] += wobble * np.sin(np.arange(80) * 0.3)
    expert = circle(30.0, 7.0, 81)[1:]

    def move(p: np.ndarray) -> np.ndarray:
        c, s = math.cos(rotation), math.sin(rotation)
        return np.column_stack([
            c * p[:, 0] - s * p[:, 1] + dx, s * p[:, 0] + c * p[:, 1] + dy, np.angle(np.exp(1j * (p[:, 2] + rotation)))
        ])  # fmt: skip

    a, b = open_loop_metrics(plan, expert), open_loop_metrics(move(plan), move(expert))
    for name in ("ade", "fde", "ahe", "fhe", "miss_rate", "score"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-7, err_msg=name)


@settings(max_examples=30, deadline=None)
@given(st.floats(0.0, 12.0), st.floats(-1.0, 1.0), st.floats(-3.0, 3.0))
def test_matches_the_sample_by_sample_loop(offset: float, turn: float, lag: float) -> None:
    from tests.eval.metrics.loop import open_loop_loop

    t = 0.1 * np.arange(1, 81)
    plan = EXPERT.copy()
    plan[:, 0] -= lag * t
    plan[:, 1] += offset * np.sin(0.5 * t)
    plan[:, 2] = np.angle(np.exp(1j * (plan[:, 2] + turn * t)))
    fast, slow = open_loop_metrics(plan, EXPERT), open_loop_loop(plan, EXPERT)
    for name in ("ade", "fde", "ahe", "fhe", "score"):
        value = getattr(fast, "score" if name == "score" else name + "_value")
        assert float(value) == pytest.approx(slow[name], abs=1e-9), name
