"""highway-env recorder: expert (IDM + MOBIL) driving in highway-v0, merge-v0, roundabout-v0 and
intersection-v0, headless at 10 Hz, recorded into Scenarios with the road network's lanes.

The env, its ego expert, the frame and the map reading live in `boxplan.scene.highway_env_world`
(the closed-loop simulator drives the same world with continuous controls).
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from boxplan.scene.highway_env_world import STEP_S, HighwayWorld, check_env_name
from boxplan.scene.scenario import Scenario

DEFAULT_MIN_DURATION_S = 5.0


def episode_seed(seed: int, episode: int) -> int:
    """The env reset seed of episode `episode` of a recording seeded `seed`: distinct per (seed, episode),
    so recordings with seeds 0 and 1 share no episode."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def record_highway(
    env_name: str,
    episodes: int,
    seed: int = 0,
    duration_s: float = 20.0,
    progress: bool = True,
    *,
    min_duration_s: float | None = None,
    max_attempts: int | None = None,
) -> list[Scenario]:
    """`episodes` Scenarios of highway-env's own expert driving `env_name`.

    Each episode resets the env with `episode_seed(seed, k)` and runs until the ego crashes, leaves
    the road or reaches a dead end, or `duration_s` passes (so a scenario has at most
    duration_s / 0.1 + 1 steps). Episodes shorter than `min_duration_s` (default: 5 s, or duration_s
    if that is shorter) are skipped and the next k is tried, up to `max_attempts` (default
    2 * episodes + 10) in all. Deterministic for a seed.
    Metadata per scenario: env, seed, episode (k), reset_seed, end_reason, crashed.
    """
    check_env_name(env_name)
    if not isinstance(episodes, int) or isinstance(episodes, bool) or episodes < 1:
        raise ValueError(f"episodes: expected an integer >= 1, got {episodes!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    if min_duration_s is None:
        min_duration_s = min(DEFAULT_MIN_DURATION_S, duration_s)
    if not (0 <= min_duration_s <= duration_s):
        raise ValueError(
            f"min_duration_s: expected 0 <= min_duration_s <= duration_s ({duration_s}), got {min_duration_s!r}"
        )
    attempts = 2 * episodes + 10 if max_attempts is None else int(max_attempts)
    world = HighwayWorld(env_name, expert=True, duration_s=duration_s)
    scenarios: list[Scenario] = []
    with tqdm(total=episodes, desc=f"highway-env {env_name}", unit="episode", disable=not progress) as bar:
        for k in range(attempts):
            if len(scenarios) == episodes:
                break
            world.reset(episode_seed(seed, k))
            world.run_expert()
            if world.time_s < min_duration_s - STEP_S / 2:
                continue
            scenarios.append(
                world.scenario(
                    f"highway-env/{env_name}/seed-{seed}/episode-{k}", {"seed": seed, "episode": k}
                )
            )
            bar.update(1)
    world.close()
    if len(scenarios) < episodes:
        raise RuntimeError(
            f"record_highway({env_name!r}): only {len(scenarios)} of {episodes} episodes lasted "
            f"{min_duration_s} s or more in {attempts} attempts; lower min_duration_s or raise max_attempts"
        )
    return scenarios
