"""Feature pipeline throughput: samples per second built from raw ScenarioNet pickles vs read from the cache.

    python bench/features.py [--data ../shared/data/scenarionet] [--batch 64]

Raw: read every pickle, build every sliding-window sample and its bev features (what training would pay
per epoch without a cache). Cache: random batches of `--batch` samples from the cache built once.
Runs on one core (torch and BLAS threads pinned to 1).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from boxplan.scene.cache import FeatureCache, build_cache  # noqa: E402
from boxplan.scene.features import FeatureConfig, sample_arrays  # noqa: E402
from boxplan.scene.readers import read_scenarios  # noqa: E402
from boxplan.scene.samples import iter_samples  # noqa: E402

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "scenarionet"


def raw_rate(data: Path, config: FeatureConfig) -> tuple[float, int]:
    start = time.perf_counter()
    scenarios = list(read_scenarios(data))
    n = 0
    for scenario in scenarios:
        for sample in iter_samples(scenario, config.sample):
            sample_arrays(sample, config)
            n += 1
    return n / (time.perf_counter() - start), n


def cache_rate(cache: FeatureCache, batch: int, seconds: float = 3.0) -> float:
    rng = np.random.default_rng(0)
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        cache.get_batch(rng.choice(len(cache), size=min(batch, len(cache)), replace=False))
        n += min(batch, len(cache))
    return n / (time.perf_counter() - start)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--batch", type=int, default=64)
    args = parser.parse_args()
    if not args.data.exists():
        print(f"no data at {args.data}: pass --data <ScenarioNet folder>", file=sys.stderr)
        return 1
    torch.set_num_threads(1)
    config = FeatureConfig()
    raw, n = raw_rate(args.data, config)
    with tempfile.TemporaryDirectory() as tmp:
        build_cache(read_scenarios(args.data), tmp, config, progress=False)
        cached = cache_rate(FeatureCache(tmp, expect=config), args.batch)
    print(f"{'path':<28}{'samples/s':>12}")
    print(f"{'raw ScenarioNet -> bev':<28}{raw:>12.0f}   ({n} samples)")
    print(f"{'cache, batch ' + str(args.batch):<28}{cached:>12.0f}")
    print(f"features: {raw:.0f} samples/s from raw ScenarioNet, {cached:.0f} samples/s from cache ({cached / raw:.0f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
