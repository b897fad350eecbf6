"""What the planner benchmarks share: the logs they drive on and a planner whose network was fitted to them.

A randomly initialised network plans to stay at the origin (its head starts at zero): from 10 m/s
that is an impossible stop, so every refinement is a relaxed one with many active limits, and the
timings say little about a working planner. `fitted_checkpoint` trains the default-size network on
the logs (imitation, jerk and curvature; FIT_EPOCHS epochs, about 10 minutes on 2 cores; on the 8
shared logs it reaches a training loss of 4 and a validation ADE of 13 m: it drives the logs it has
seen, which is what the timings need), keeps the checkpoint under runs/bench/ and reuses it on later
runs. `--checkpoint` in the benchmarks takes any other trained checkpoint instead. With `recipe`, the
network and its features are those of a TOML config (the deployed recipe, configs/train.toml: its
[features] and [model] tables), fitted the same way.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "scenarionet"
FIT_DIR = Path(__file__).resolve().parents[1] / "runs" / "bench"
FIT_EPOCHS = 12
RECIPE = Path(__file__).resolve().parents[1] / "configs" / "train.toml"


def bench_logs() -> tuple[list, str]:
    """The shared ScenarioNet logs, or two highway-env recordings without them; and their name."""
    from boxplan.scene.readers import read_scenarios
    from boxplan.scene.sources import load_scenarios

    if SHARED.exists():
        return read_scenarios(SHARED), f"{SHARED} (nuScenes)"
    source = "highway-env:highway-v0:2"
    return load_scenarios(source, progress=False), source


def fitted_checkpoint(logs: list, name: str, epochs: int = FIT_EPOCHS, recipe: Path | None = None) -> Path:
    """A default-size network (or `recipe`'s [model] on its [features]) fitted to `logs` for `epochs`
    epochs (cached in runs/bench/<name>)."""
    from boxplan.losses import LossWeights
    from boxplan.model import ModelConfig, TrainConfig, train
    from boxplan.scene.cache import FeatureCache, build_cache
    from boxplan.scene.features import FeatureConfig

    out = FIT_DIR / name
    done = out / "train" / "fitted.txt"
    if done.exists() and Path(done.read_text().strip()).exists():
        return Path(done.read_text().strip())
    features = FeatureConfig.from_toml(recipe) if recipe else FeatureConfig()
    build_cache(logs, out / "cache", features, progress=False)
    config = TrainConfig(
        epochs=epochs,
        batch_size=32,
        lr=2e-3,
        model=replace(TrainConfig.from_toml(recipe).model if recipe else ModelConfig(),
                      agent_features=features.agent_features, map_features=features.map_features),
        loss=LossWeights(imitation=1.0, jerk=1e-5, curvature=1e-3, collision=0.0),
        device="cpu",
    )
    print(f"fitting the benchmark network: {epochs} epochs on {len(logs)} logs -> {out} (once; reused later)")
    result = train(config, FeatureCache(out / "cache", expect=features), out / "train", progress=False, features=features.to_dict())
    checkpoint = Path(result.checkpoint)
    done.write_text(str(checkpoint))
    return checkpoint


def planner_for(checkpoint: str | Path | None, logs: list, recipe: Path | None = None):  # noqa: ANN201
    """Planner (with the default refiner) on `checkpoint`, or on a network fitted to `logs` (the
    `bench_logs`, so cached under the name of their source; with `recipe`, that config's network)."""
    from boxplan.planner import Planner
    from boxplan.refine import QPRefiner

    name = ("scenarionet" if SHARED.exists() else "highway") + ("-recipe" if recipe else "")
    path = Path(checkpoint) if checkpoint else fitted_checkpoint(logs, name, recipe=recipe)
    return Planner.from_checkpoint(path, refiner=QPRefiner()), path
