"""The ablation table: per variant and metric, the mean over seeds with its 95% t interval, and the
paired (by seed) difference from the baseline, marked when its interval excludes zero; written as
Markdown, CSV and JSON (the HTML page is boxplan.eval.ablation.page)."""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from boxplan.eval.ablation.grid import DRIVE_MODES
from boxplan.eval.ablation.stats import CONFIDENCE, Interval, paired_difference, t_interval
from boxplan.eval.metrics.open_loop import HORIZONS
from boxplan.scene.cache import write_bytes_atomic, write_json_atomic

_OL_KINDS = ("ade", "fde", "ahe", "fhe", "miss_rate")
_OL_LABELS = {"ade": ("ADE", "m"), "fde": ("FDE", "m"), "ahe": ("AHE", "rad"), "fhe": ("FHE", "rad"),
              "miss_rate": ("miss rate", "")}  # fmt: skip
_CL_ORDER = (
    "score", "at_fault", "no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
    "driving_direction_compliance", "ego_progress_along_expert_route", "time_to_collision_within_bound",
    "speed_limit_compliance", "crashed", "off_road", "progress_m", "ego_is_comfortable", "kinematic_feasibility",
    "failed",
)  # fmt: skip
_CL_LABELS = {
    "score": "closed-loop score (CLS)",
    "at_fault": "at-fault collision rate",
    "crashed": "crash rate",
    "off_road": "off-road rate",
    "progress_m": "progress (m)",
    "ego_is_comfortable": "comfortable (share)",
    "kinematic_feasibility": "kinematically feasible (share)",
    "failed": "failed scenarios",
}
_LOWER_IS_BETTER_CL = frozenset({"at_fault", "crashed", "off_road", "failed"})
_OL_KEY = re.compile(r"^ol_(?P<kind>ade|fde|ahe|fhe|miss_rate)_(?P<h>[0-9.]+)s$")


def split_mode(key: str) -> tuple[str, str]:
    """A metric key and its closed-loop drive mode: 'cl_crashed@raw' -> ('cl_crashed', 'raw');
    ('ol_ade_8s', '') for a key of no mode."""
    base, _, mode = key.partition("@")
    return base, mode


def metric_label(key: str) -> str:
    """A reader's name for a metric key (ol_ade_3s -> 'ADE @3 s (m)', cl_crashed -> 'crash rate',
    cl_crashed@raw -> 'crash rate, raw')."""
    key, mode = split_mode(key)
    suffix = f", {mode}" if mode else ""
    m = _OL_KEY.match(key)
    if m:
        name, unit = _OL_LABELS[m["kind"]]
        return f"{name} @{m['h']} s" + (f" ({unit})" if unit else "")
    if key == "ol_ols":
        return "open-loop score (OLS)"
    if key.startswith("cl_"):
        k = key[3:]
        return _CL_LABELS.get(k, k.replace("_", " ")) + suffix
    return key + suffix


def better_direction(key: str) -> int:
    """+1 when higher is better, -1 when lower is better, 0 when unknown."""
    key, _ = split_mode(key)
    if _OL_KEY.match(key):
        return -1
    if key == "ol_ols":
        return 1
    if key.startswith("cl_"):
        return -1 if key[3:] in _LOWER_IS_BETTER_CL else 1
    return 0


def _order(key: str) -> tuple[int, int, float, str]:
    """Open loop by kind and horizon, then closed loop by metric with raw before refined."""
    base, mode = split_mode(key)
    m = _OL_KEY.match(base)
    if m:
        return (0, _OL_KINDS.index(m["kind"]), float(m["h"]), key)
    if base == "ol_ols":
        return (1, 0, 0.0, key)
    if base.startswith("cl_") and base[3:] in _CL_ORDER:
        rank = DRIVE_MODES.index(mode) if mode in DRIVE_MODES else -1
        return (2, _CL_ORDER.index(base[3:]), float(rank), key)
    return (3, 0, 0.0, key)


def headline_metrics(metrics: Iterable[str]) -> list[str]:
    """The metrics the page plots: ADE / FDE / miss rate at the longest horizon, OLS, closed-loop scores."""
    present = list(metrics)
    longest = [h for h in sorted(HORIZONS, reverse=True) if f"ol_ade_{h:g}s" in present][:1]
    wanted = [f"ol_{k}_{h:g}s" for h in longest for k in ("ade", "fde", "miss_rate")] + ["ol_ols"]
    closed = ("score", "at_fault", "crashed", "off_road", "progress_m", "ego_is_comfortable", "kinematic_feasibility")
    wanted += [f"cl_{k}{mode}" for k in closed for mode in ("", *(f"@{m}" for m in DRIVE_MODES))]
    return [k for k in wanted if k in present]


@dataclass(frozen=True)
class Cell:
    """One variant's metric: per-seed values, their mean interval, and (non-baseline) the paired
    difference from the baseline."""

    values: dict[int, float]
    interval: Interval | None
    diff: Interval | None

    @property
    def marked(self) -> bool:
        return self.diff is not None and self.diff.excludes_zero


@dataclass
class AblationTable:
    variants: list[str]
    baseline: str
    seeds: list[int]
    metrics: list[str]
    cells: dict[tuple[str, str], Cell]
    runs: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def cell(self, variant: str, metric: str) -> Cell:
        return self.cells.get((variant, metric), Cell({}, None, None))

    def marked(self) -> list[tuple[str, str, Cell]]:
        """(variant, metric, cell) of every difference from the baseline whose interval excludes zero."""
        return [(v, m, self.cell(v, m)) for m in self.metrics for v in self.variants if self.cell(v, m).marked]


def build_table(
    variants: list[str],
    baseline: str,
    seeds: list[int],
    records: Mapping[tuple[str, int], dict[str, Any]],
    failures: Iterable[dict[str, Any]] = (),
) -> AblationTable:
    """The table of `records` ({(variant, seed): metrics record with a "metrics" dict})."""
    metrics = sorted({k for r in records.values() for k in r.get("metrics", {})}, key=_order)
    cells: dict[tuple[str, str], Cell] = {}
    for m in metrics:
        base = {s: records[(baseline, s)]["metrics"].get(m) for s in seeds if (baseline, s) in records}
        for v in variants:
            values = {s: records[(v, s)]["metrics"].get(m) for s in seeds if (v, s) in records}
            values = {s: x for s, x in values.items() if x is not None}
            diff = None if v == baseline else paired_difference(values, base)
            cells[(v, m)] = Cell(values, t_interval(list(values.values())), diff)
    runs = [_run_row(records[k]) for k in sorted(records, key=lambda k: (variants.index(k[0]), k[1]))]
    table = AblationTable(variants, baseline, list(seeds), metrics, cells, runs, list(failures))
    table.notes = _notes(table)
    return table


def _closed_loop_count(cl: dict[str, Any], key: str) -> int | None:
    """cl's count `key` (ok / failed): one mode's summary, or the sum over {"raw": ..., "refined": ...}."""
    if key in cl or not cl:
        return cl.get(key)
    parts = [v.get(key) for v in cl.values() if isinstance(v, dict) and v.get(key) is not None]
    return sum(parts) if parts else None


def _run_row(r: dict[str, Any]) -> dict[str, Any]:
    cl = r.get("closed_loop") or {}
    last = (r.get("train") or {}).get("last_epoch") or {}
    return {
        "variant": r["variant"], "seed": r["seed"], "config_hash": r.get("config_hash"),
        "epochs": (r.get("train") or {}).get("epochs"), "val_ade": last.get("val_ade"),
        "train_s": (r.get("seconds") or {}).get("train"), "closed_loop_ok": _closed_loop_count(cl, "ok"),
        "closed_loop_failed": _closed_loop_count(cl, "failed"), "open_loop_frames": (r.get("open_loop") or {}).get("frames"),
    }  # fmt: skip


def _notes(table: AblationTable) -> list[str]:
    pct = f"{CONFIDENCE * 100:g}%"
    notes = [
        f"Each value is the mean over seeds ± the half-width of its {pct} Student-t interval (n − 1 degrees "
        f"of freedom). Differences from the baseline ({table.baseline}) are paired by seed: the interval is "
        f"that of the per-seed differences, and a difference is marked * when its interval excludes zero.",
    ]
    if len(table.seeds) == 1:
        notes.append(
            "With one seed there is no interval: the values are single runs, and no paired difference can be "
            "tested, so nothing is marked. Run with --seeds 3 or more for intervals."
        )
    elif any(c.interval is not None and c.interval.n == 1 for c in table.cells.values()):
        notes.append("Where only one seed finished there is no interval, and nothing is marked.")
    if table.metrics and not any(table.cell(table.baseline, m).values for m in table.metrics):
        notes.append(f"The baseline ({table.baseline}) has no finished run: no difference can be computed.")
    ol = [k for k in table.metrics if k.startswith("ol_ade_")]
    if ol and len(ol) < len(HORIZONS):
        notes.append(
            f"The plan horizon reaches only {', '.join(k[7:-1] + ' s' for k in ol)} of the open-loop horizons "
            f"{', '.join(f'{h:g} s' for h in HORIZONS)}: the open-loop score (OLS) is over those."
        )
    failed_cl = sum(x for v in table.variants for x in table.cell(v, "cl_failed").values.values())
    if failed_cl:
        notes.append(
            f"{failed_cl:g} closed-loop scenario run(s) failed and are left out of the closed-loop means: see "
            "runs/<variant>/seed<k>/closed_loop/results.csv for their errors."
        )
    if table.failures:
        notes.append(f"{len(table.failures)} run(s) failed and are left out (listed below); rerun to retry them.")
    return notes


def fmt(x: float | None, digits: int = 4) -> str:
    """A number for tables: `digits` significant digits, a true minus sign, '–' for none."""
    if x is None:
        return "–"
    return f"{x:.{digits}g}".replace("-", "−")


def interval_text(iv: Interval | None, signed: bool = False) -> str:
    """'mean ± half' (or the mean alone when there is no interval); signed: '+' before positives."""
    if iv is None:
        return "–"
    mean = ("+" if signed and iv.mean > 0 else "") + fmt(iv.mean)
    return mean if iv.half_width is None else f"{mean} ± {fmt(iv.half_width, 2)}"


def _md(text: str) -> str:
    return re.sub(r"([\\|*_`\[\]<>])", r"\\\1", text)


def to_markdown(table: AblationTable, title: str = "Loss ablation") -> str:
    """Two tables (metrics × variants): mean ± interval, marked *, then the differences from the baseline."""
    head = [_md(v) + (" (baseline)" if v == table.baseline else "") for v in table.variants]
    lines = [f"# {_md(title)}", "", f"{len(table.variants)} variants × {len(table.seeds)} seed(s); "
             f"baseline: **{_md(table.baseline)}**.", ""]  # fmt: skip
    lines += [f"- {_md(n)}" for n in table.notes] + [""]
    lines += ["## Mean ± 95% interval over seeds", "", "| metric | " + " | ".join(head) + " |",
              "|---|" + "---|" * len(head)]  # fmt: skip
    for m in table.metrics:
        cells = []
        for v in table.variants:
            c = table.cell(v, m)
            text = interval_text(c.interval)
            cells.append(f"**{text}** \\*" if c.marked else text)
        lines.append(f"| {_md(metric_label(m))} | " + " | ".join(cells) + " |")
    others = [v for v in table.variants if v != table.baseline]
    if others:
        lines += ["", f"## Difference from the baseline ({_md(table.baseline)}), paired by seed", "",
                  "| metric | " + " | ".join(_md(v) for v in others) + " |", "|---|" + "---|" * len(others)]  # fmt: skip
        for m in table.metrics:
            cells = []
            for v in others:
                c = table.cell(v, m)
                text = interval_text(c.diff, signed=True)
                cells.append(f"**{text}** \\*" if c.marked else text)
            lines.append(f"| {_md(metric_label(m))} | " + " | ".join(cells) + " |")
    if table.failures:
        lines += ["", "## Failed runs", ""]
        lines += [f"- {_md(f['variant'])} seed {f['seed']}: {_md(str(f['error']))}" for f in table.failures]
    return "\n".join(lines) + "\n"


CSV_COLUMNS = (
    "variant", "is_baseline", "metric", "label", "better", "n_seeds", "mean", "ci_low", "ci_high", "half_width",
    "diff_n", "diff_mean", "diff_low", "diff_high", "marked", "values",
)  # fmt: skip


def to_csv(table: AblationTable) -> str:
    """One row per (variant, metric); values as 'seed:value' pairs separated by ';'."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for v in table.variants:
        for m in table.metrics:
            c = table.cell(v, m)
            iv, d = c.interval, c.diff
            writer.writerow({
                "variant": v, "is_baseline": int(v == table.baseline), "metric": m, "label": metric_label(m),
                "better": {1: "higher", -1: "lower", 0: ""}[better_direction(m)],
                "n_seeds": iv.n if iv else 0, "mean": _num(iv.mean if iv else None),
                "ci_low": _num(iv.low if iv else None), "ci_high": _num(iv.high if iv else None),
                "half_width": _num(iv.half_width if iv else None), "diff_n": d.n if d else "",
                "diff_mean": _num(d.mean if d else None), "diff_low": _num(d.low if d else None),
                "diff_high": _num(d.high if d else None), "marked": int(c.marked),
                "values": ";".join(f"{s}:{x!r}" for s, x in sorted(c.values.items())),
            })  # fmt: skip
    return text.getvalue()


def _num(x: float | None) -> str:
    return "" if x is None else repr(float(x))


def _interval_json(iv: Interval | None) -> dict[str, Any] | None:
    if iv is None:
        return None
    return {"n": iv.n, "mean": iv.mean, "low": iv.low, "high": iv.high, "half_width": iv.half_width}


def to_json(table: AblationTable) -> dict[str, Any]:
    return {
        "baseline": table.baseline,
        "variants": table.variants,
        "seeds": table.seeds,
        "confidence": CONFIDENCE,
        "metrics": [{"key": m, "label": metric_label(m), "better": better_direction(m)} for m in table.metrics],
        "cells": [
            {"variant": v, "metric": m, "values": {str(s): x for s, x in sorted(c.values.items())},
             "interval": _interval_json(c.interval), "diff": _interval_json(c.diff), "marked": c.marked}
            for (v, m), c in table.cells.items()
        ],  # fmt: skip
        "runs": table.runs,
        "failures": table.failures,
        "notes": table.notes,
    }


def write_table(table: AblationTable, out: Path) -> dict[str, Path]:
    """ablation.md, ablation.csv, ablation.json and ablation.html under `out`, each written atomically."""
    from boxplan.eval.ablation.page import to_html

    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / f"ablation.{k}" for k in ("md", "csv", "json", "html")}
    write_bytes_atomic(paths["md"], to_markdown(table).encode())
    write_bytes_atomic(paths["csv"], to_csv(table).encode())
    write_json_atomic(paths["json"], to_json(table))
    write_bytes_atomic(paths["html"], to_html(table).encode())
    return paths


__all__ = [
    "AblationTable",
    "Cell",
    "build_table",
    "better_direction",
    "headline_metrics",
    "interval_text",
    "metric_label",
    "split_mode",
    "to_csv",
    "to_json",
    "to_markdown",
    "write_table",
]
