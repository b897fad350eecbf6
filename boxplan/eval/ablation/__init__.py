"""Loss ablation studies (`boxplan ablate`): a grid of training variants, each trained with several
seeds and evaluated open loop and closed loop on the held-out split, tabulated as mean +- 95% interval
with the differences from the baseline marked where their paired interval excludes zero.

    from boxplan.eval.ablation import ablate
    result = ablate("configs/ablation.toml", "caches/highway", seeds=3, out="runs/ablation", jobs=2)
    result.table.marked()      # [(variant, metric, cell), ...]
"""

from boxplan.eval.ablation.ablate import AblationResult, ablate, ablate_command
from boxplan.eval.ablation.grid import (
    AblationGrid,
    DataConfig,
    EvalConfig,
    GridError,
    Variant,
    grid_from_dict,
    load_grid,
)
from boxplan.eval.ablation.stats import Interval, paired_difference, t_interval
from boxplan.eval.ablation.table import AblationTable, build_table

__all__ = [
    "AblationGrid",
    "AblationResult",
    "AblationTable",
    "DataConfig",
    "EvalConfig",
    "GridError",
    "Interval",
    "Variant",
    "ablate",
    "ablate_command",
    "build_table",
    "grid_from_dict",
    "load_grid",
    "paired_difference",
    "t_interval",
]
