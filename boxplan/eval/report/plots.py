"""The report's figures (matplotlib, Agg), each returned as a PNG data URI to embed in the page.

No text from the data goes into a figure (scenario ids go in the page's captions, escaped), so no
data can reach matplotlib's mathtext parser. Figures are plain `Figure` objects rendered by Agg, never
pyplot's, and the style is set for each figure only (`styled`): matplotlib's backend and rcParams are
the process's own before and after.
"""

from __future__ import annotations

import base64
import functools
import io
from collections.abc import Callable
from typing import TypeVar

from boxplan.extras import require

require("report")  # before matplotlib: a missing package is named with its pip line

import matplotlib  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.ticker import NullLocator  # noqa: E402

from boxplan.kinematics import Limits, VehicleParams  # noqa: E402

from .analysis import CHECK_BY_KEY, HIST_SIGNALS, bounds  # noqa: E402
from .data import PLAN_DT, Rollout  # noqa: E402

COLORS = {"raw": "#e8702a", "refined": "#1f6fb2", "expert": "#2a9d5c", "ego": "#222222"}
LABELS = {"raw": "raw", "refined": "refined", "expert": "expert"}
WIDTHS = {"raw": 1.3, "refined": 2.4, "expert": 1.8}
BOUND_COLOR = "#c0392b"
DPI = 100

STYLE = {
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.color": "#e6e6e6",
    "grid.linewidth": 0.6,
    "legend.frameon": False,
}

F = TypeVar("F", bound=Callable[..., str])


def styled(draw: F) -> F:
    """Run a figure function with STYLE in force, for that figure only."""

    @functools.wraps(draw)
    def wrapper(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        with matplotlib.rc_context(STYLE):
            return draw(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def to_data_uri(fig: Figure) -> str:
    """Render `fig` with Agg: 'data:image/png;base64,...'."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)  # fixed margins: a tight bbox would draw everything twice
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def _bound_lines(ax: Axes, lower: float, upper: float, vertical: bool = True) -> None:
    line = ax.axvline if vertical else ax.axhline
    for value in (lower, upper):
        line(value, color=BOUND_COLOR, linestyle="--", linewidth=1.0)


@styled
def histograms_figure(
    hist: dict[str, dict[str, np.ndarray]],
    edges: dict[str, np.ndarray],
    kinds: tuple[str, ...],
    params: VehicleParams,
    limits: Limits,
) -> str:
    """Per-step distributions of the HIST_SIGNALS per plan kind (share of steps, log scale), bounds dashed.

    hist: kind -> signal -> [bins] counts; edges: signal -> [bins + 1].
    """
    fig = Figure(figsize=(12.0, 6.4))
    axes = fig.subplots(2, 3)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.09, top=0.95, wspace=0.28, hspace=0.42)
    for ax, signal in zip(axes.ravel(), HIST_SIGNALS):
        e = edges[signal.name]
        smallest, largest = 1.0, 0.0
        for kind in kinds:
            counts = hist[kind][signal.name]
            if counts.sum() == 0:
                continue
            share = counts / counts.sum()
            ax.stairs(share, e, color=COLORS[kind], label=LABELS[kind], linewidth=1.4)
            smallest, largest = min(smallest, share[share > 0].min()), max(largest, share.max())
        check = CHECK_BY_KEY[signal.check]
        _bound_lines(ax, *bounds(check, params, limits))
        ax.set_yscale("log")
        ax.yaxis.set_minor_locator(NullLocator())  # log minor ticks cost more to lay out than the rest
        if largest > 0:  # at least two decades, so the log axis always has labelled ticks
            ax.set_ylim(min(smallest / 2.0, largest / 150.0), min(1.0, largest * 2.0))
        ax.set_xlim(e[0], e[-1])
        ax.set_title(signal.label)
        ax.set_xlabel(check.unit)
        ax.set_ylabel("share of steps")
    legend = axes.ravel()[-1]
    legend.axis("off")
    handles = [Line2D([], [], color=COLORS[k], linewidth=2) for k in kinds]
    handles.append(Line2D([], [], color=BOUND_COLOR, linestyle="--"))
    legend.legend(handles, [LABELS[k] for k in kinds] + ["bound"], loc="center", fontsize=11)
    legend.text(
        0.5,
        0.12,
        "values past the axis ends are\ncounted in the outermost bins",
        ha="center",
        transform=legend.transAxes,
        color="#666",
    )
    return to_data_uri(fig)


@styled
def displacement_figure(mean: np.ndarray, peak: np.ndarray) -> str:
    """Distributions over plans of the mean and the largest raw-to-refined distance (m)."""
    fig = Figure(figsize=(7.0, 3.2))
    ax = fig.subplots()
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.16, top=0.96)
    top = max(float(np.percentile(peak, 99.5)) if len(peak) else 1.0, 1e-3)
    e = np.linspace(0.0, top, 50).tolist()
    ax.hist(np.clip(mean, 0, top), bins=e, color=COLORS["refined"], alpha=0.75, label="mean per plan")
    ax.hist(
        np.clip(peak, 0, top),
        bins=e,
        histtype="step",
        color=COLORS["raw"],
        linewidth=1.6,
        label="max per plan",
    )
    ax.axvline(float(mean.mean()) if len(mean) else 0.0, color="#333", linestyle=":", label="mean of means")
    ax.set_xlabel("distance between raw and refined poses (m)")
    ax.set_ylabel("plans")
    ax.legend()
    return to_data_uri(fig)


def _boxes(poses: np.ndarray, size: np.ndarray) -> np.ndarray:
    """[N, 3] poses and [N, 2] (length, width) -> [N, 4, 2] corners."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    half = size / 2.0
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)  # [4, 2]
    dx = local[None, :, 0] * half[:, None, 0]
    dy = local[None, :, 1] * half[:, None, 1]
    x = poses[:, None, 0] + c[:, None] * dx - s[:, None] * dy
    y = poses[:, None, 1] + s[:, None] * dx + c[:, None] * dy
    return np.stack([x, y], axis=-1)


def _view(paths: list[np.ndarray], margin: float = 12.0) -> tuple[float, float, float, float]:
    """A square window (x0, x1, y0, y1) around the points of `paths`."""
    points = np.concatenate([p[:, :2] for p in paths if len(p)])
    points = points[np.isfinite(points).all(axis=1)]
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre, half = (lo + hi) / 2.0, max(float((hi - lo).max()) / 2.0 + margin, 15.0)
    return centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half


def _series_range(series: dict[str, np.ndarray], lower: float, upper: float) -> tuple[float, float]:
    """y-limits showing the bounds and the data, cut at 4 bound spans past either bound (spikes would
    flatten everything else); the cut is marked in the plot by the lines leaving the axes."""
    span = upper - lower
    values = np.concatenate([v for v in series.values()]) if series else np.zeros(0)
    values = values[np.isfinite(values)]
    lo = min(lower, float(values.min())) if len(values) else lower
    hi = max(upper, float(values.max())) if len(values) else upper
    lo, hi = max(lo, lower - 4 * span), min(hi, upper + 4 * span)
    pad = 0.06 * (hi - lo)
    return lo - pad, hi + pad


@styled
def scenario_figure(
    r: Rollout,
    plan: int,
    check_key: str,
    series: dict[str, np.ndarray],
    kinds: tuple[str, ...],
    params: VehicleParams,
    limits: Limits,
) -> str:
    """Top-down at the worst plan's step (map, agents, raw / refined / expert paths, driven ego) and
    the time series of the violating signal along that plan with its bounds. `r` read with scene=True;
    kinds: the plan kinds the run has; series: kind -> [T]."""
    fig = Figure(figsize=(11.5, 4.6))
    top, ts = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.25]})
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.12, top=0.93, wspace=0.22)
    series = {k: v for k, v in series.items() if k in kinds}
    paths = {"raw": r.raw[plan], "refined": r.plans[plan]} if "refined" in kinds else {"raw": r.raw[plan]}
    at = int(r.steps[plan])
    if r.has_expert and "expert" in kinds:
        t = r.horizon
        stop = min(len(r.expert_track), at + 1 + t)
        idx = np.arange(at + 1, stop)
        paths["expert"] = r.expert_track[idx, :3][r.expert_valid[idx]]
    x0, x1, y0, y1 = _view([*paths.values(), r.ego[plan : plan + 1]])
    if r.lanes:
        top.add_collection(LineCollection(r.lanes, colors="#c9ced6", linewidths=0.7, zorder=1))
    if len(r.agents):
        seen = r.agents_valid[:, plan]
        corners = _boxes(r.agents[seen, plan, :3].astype(np.float64), r.agents_size[seen])
        top.add_collection(
            PolyCollection(
                list(corners), facecolors="#b8c4d6", edgecolors="#5b6b82", linewidths=0.6, zorder=2
            )
        )
    ego_box = _boxes(r.ego[plan : plan + 1, :3], np.asarray(r.ego_size, np.float64)[None])
    top.add_collection(PolyCollection(list(ego_box), facecolors="#333333", edgecolors="#000000", zorder=4))
    top.plot(
        r.ego[:, 0],
        r.ego[:, 1],
        color=COLORS["ego"],
        linestyle="--",
        linewidth=1.0,
        label="driven ego",
        zorder=3,
    )
    for kind in ("expert", "refined", "raw"):  # raw thin on top of refined, so both stay visible
        if kind in paths and len(paths[kind]):
            p = paths[kind]
            top.plot(
                p[:, 0], p[:, 1], color=COLORS[kind], linewidth=WIDTHS[kind], label=LABELS[kind], zorder=5
            )
    top.set_xlim(x0, x1)
    top.set_ylim(y0, y1)
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.set_title(f"top-down at plan {plan} (t = {r.timestamps[plan] - r.timestamps[0]:.1f} s)")
    top.legend(loc="best", fontsize=8)
    check = CHECK_BY_KEY[check_key]
    lower, upper = bounds(check, params, limits)
    for kind in ("expert", "refined", "raw"):
        if kind in series:
            v = series[kind]
            ts.plot(
                PLAN_DT * np.arange(1, len(v) + 1),
                v,
                color=COLORS[kind],
                linewidth=WIDTHS[kind],
                label=LABELS[kind],
            )
    _bound_lines(ts, lower, upper, vertical=False)
    y0, y1 = _series_range(series, lower, upper)
    ts.axhspan(upper, y1, color=BOUND_COLOR, alpha=0.06)
    ts.axhspan(y0, lower, color=BOUND_COLOR, alpha=0.06)
    ts.set_ylim(y0, y1)
    ts.set_xlabel("time into the plan (s)")
    ts.set_ylabel(check.unit)
    ts.set_title(f"{check.group}: {check.label.lower()}")
    ts.legend(loc="best", fontsize=8)
    return to_data_uri(fig)
