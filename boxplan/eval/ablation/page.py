"""The ablation's HTML page: one self-contained file (plots as embedded PNGs), all data text escaped.

The first screen answers: which variants differ from the baseline, on what, and by how much.
"""

from __future__ import annotations

import base64
import io
from html import escape

import numpy as np

from boxplan.eval.ablation.table import (
    AblationTable,
    better_direction,
    fmt,
    headline_metrics,
    interval_text,
    metric_label,
    split_mode,
)

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
td.better { background: #d9f2d9; } td.worse { background: #f8d7d7; } td.marked { font-weight: bold; }
td small { display: block; color: #555; font-weight: normal; }
.findings li { margin: 0.2em 0; } .note { color: #444; } img { max-width: 100%; }
"""


def _verdict(metric: str, diff_mean: float) -> str:
    """'better', 'worse' or '' for a difference (variant - baseline) of `metric`."""
    direction = better_direction(metric)
    if direction == 0 or diff_mean == 0:
        return ""
    return "better" if direction * diff_mean > 0 else "worse"


def _findings(table: AblationTable) -> str:
    marked = table.marked()
    if len(table.seeds) < 2:
        return "<p><strong>One seed: no intervals, so no difference from the baseline can be marked.</strong></p>"
    if not marked:
        return (f"<p><strong>No difference from the baseline ({escape(table.baseline)}) has a 95% interval that "
                "excludes zero.</strong></p>")  # fmt: skip
    items = []
    for v, m, c in marked:
        verdict = _verdict(m, c.diff.mean) if c.diff else ""
        items.append(
            f"<li><b>{escape(v)}</b>: {escape(metric_label(m))} {escape(interval_text(c.diff, signed=True))}"
            + (f" ({verdict})" if verdict else "") + "</li>"
        )
    return (f"<p>Differences from the baseline (<b>{escape(table.baseline)}</b>) whose 95% interval excludes "
            f"zero:</p><ul class='findings'>{''.join(items)}</ul>")  # fmt: skip


def _table_html(table: AblationTable) -> str:
    head = "".join(
        f"<th>{escape(v)}{' (baseline)' if v == table.baseline else ''}</th>" for v in table.variants
    )
    rows = []
    for m in table.metrics:
        cells = []
        for v in table.variants:
            c = table.cell(v, m)
            classes = []
            extra = ""
            if c.diff is not None:
                extra = f"<small>Δ {escape(interval_text(c.diff, signed=True))}{' *' if c.marked else ''}</small>"
                if c.marked:
                    classes += ["marked", _verdict(m, c.diff.mean)]
            cls = f" class='{' '.join(x for x in classes if x)}'" if classes else ""
            cells.append(f"<td{cls}>{escape(interval_text(c.interval))}{extra}</td>")
        rows.append(f"<tr><td>{escape(metric_label(m))}</td>{''.join(cells)}</tr>")
    return f"<table><tr><th>metric</th>{head}</tr>{''.join(rows)}</table>"


def _png(fig) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90, metadata={"Software": None})
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _is_share(metric: str) -> bool:
    """Scores, rates and shares in [0, 1] (drawn on a fixed 0..1 axis)."""
    metric, _ = split_mode(metric)
    return metric == "ol_ols" or metric.startswith("ol_miss_rate") or (
        metric.startswith("cl_") and metric not in ("cl_progress_m", "cl_failed")
    )


def bar_chart(table: AblationTable, metrics: list[str]) -> str | None:
    """Base64 PNG: one panel per metric, a bar per variant (mean), 95% interval error bars, the seeds as
    dots; the baseline's bar is grey and marked variants are outlined with a star."""
    if not metrics:
        return None
    from boxplan.extras import require

    require("report")
    from matplotlib.figure import Figure  # rendered by Agg; pyplot's state is left alone

    cols = min(3, len(metrics))
    rows = (len(metrics) + cols - 1) // cols
    width = max(3.6, 0.55 * len(table.variants) + 1.5)
    fig = Figure(figsize=(width * cols, 3.2 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    x = np.arange(len(table.variants))
    for ax, m in zip(axes.flat, metrics):
        means, errs, colors, edges = [], [], [], []
        for i, v in enumerate(table.variants):
            c = table.cell(v, m)
            means.append(c.interval.mean if c.interval else np.nan)
            errs.append(c.interval.half_width if c.interval and c.interval.half_width is not None else 0.0)
            colors.append("#9e9e9e" if v == table.baseline else "#4c78a8")
            edges.append("#d62728" if c.marked else "none")
            if c.values:
                ax.plot([i] * len(c.values), list(c.values.values()), "k.", markersize=4, zorder=3)
            if c.marked:
                top = means[-1] + errs[-1]
                ax.annotate("*", (i, top), ha="center", va="bottom", fontsize=14, color="#d62728")
        ax.bar(x, means, yerr=errs, color=colors, edgecolor=edges, linewidth=2, capsize=3)
        if _is_share(m):
            ax.set_ylim(0.0, 1.08)
        ax.set_title(metric_label(m), fontsize=10)
        ax.set_xticks(x, table.variants, rotation=30, ha="right", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(metrics) :]:
        ax.axis("off")
    fig.tight_layout()
    return _png(fig)


def _runs_html(table: AblationTable) -> str:
    cols = ("variant", "seed", "epochs", "val_ade", "train_s", "open_loop_frames", "closed_loop_ok",
            "closed_loop_failed", "config_hash")  # fmt: skip
    head = "".join(f"<th>{escape(c)}</th>" for c in cols)
    body = []
    for r in table.runs:
        cells = []
        for c in cols:
            v = r.get(c)
            cells.append(f"<td>{escape(fmt(v) if isinstance(v, float) else '–' if v is None else str(v))}</td>")
        body.append(f"<tr>{''.join(cells)}</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def to_html(table: AblationTable, title: str = "Loss ablation") -> str:
    """The whole page as one string."""
    chart = bar_chart(table, headline_metrics(table.metrics))
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>{escape(title)}</title><style>{STYLE}</style></head><body>",
        f"<h1>{escape(title)}</h1>",
        f"<p>{len(table.variants)} variants × {len(table.seeds)} seed(s); baseline: "
        f"<b>{escape(table.baseline)}</b>.</p>",
        _findings(table),
        _table_html(table),
        "".join(f"<p class='note'>{escape(n)}</p>" for n in table.notes),
    ]
    if chart:
        parts += ["<h2>Headline metrics</h2>",
                  "<p class='note'>Bars: mean over seeds; whiskers: 95% interval; dots: the seeds; grey: the "
                  "baseline; red outline and *: the difference from the baseline excludes zero.</p>",
                  f"<img alt='bar charts of the headline metrics' src='data:image/png;base64,{chart}'>"]  # fmt: skip
    parts += ["<h2>Runs</h2>", _runs_html(table)]
    if table.failures:
        items = "".join(
            f"<li><b>{escape(str(f['variant']))}</b> seed {escape(str(f['seed']))}: "
            f"<code>{escape(str(f['error']))}</code></li>"
            for f in table.failures
        )
        parts += ["<h2>Failed runs</h2>", f"<ul>{items}</ul>"]
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


__all__ = ["bar_chart", "to_html"]
