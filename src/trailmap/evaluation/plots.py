"""Charts of the evaluation's figures, drawn with matplotlib (Agg backend: no display, the
DejaVu fonts matplotlib ships, no downloads). Each function returns PNG bytes; the caller
writes them.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence

from trailmap.evaluation.sweep import METRICS, SweepSummary

METRIC_TITLES: dict[str, str] = {
    "time_s": "time", "distance_m": "distance", "on_trail_pct": "share of the drive on trail",
}
METRIC_LABELS: dict[str, str] = {
    "time_s": "time to traverse (s)",
    "distance_m": "distance driven (m)",
    "on_trail_pct": "on trail (%)",
}
OURS_COLOUR, PAPER_COLOUR = "#1f77b4", "#d62728"


def _figure(figsize: tuple[float, float]):
    """A figure on an Agg canvas (no pyplot, no display), laid out by constrained layout."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_png(fig) -> bytes:
    """The figure as PNG bytes (no timestamp or version in the metadata: same chart, same
    bytes)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi, metadata={"Software": None})
    return buf.getvalue()


def sweep_metrics_png(
    summaries: Sequence[SweepSummary],
    route: str,
    paper: Mapping[float, tuple[float, ...]] | None = None,
) -> bytes:
    """The sweep's ``metrics.png`` (:func:`sweep_metrics_figure`)."""
    return figure_png(sweep_metrics_figure(summaries, route, paper))


def sweep_metrics_figure(
    summaries: Sequence[SweepSummary],
    route: str,
    paper: Mapping[float, tuple[float, ...]] | None = None,
):
    """One panel per metric of :data:`METRICS` against the fusion weight w: our mean with ±1
    sample-std error bars over the successful runs and, where given, the paper's Table I
    means as a second series (``paper``: w -> one value per metric, in METRICS' order)."""
    from matplotlib.ticker import MaxNLocator

    fig = _figure(figsize=(12.0, 4.2))
    axes = fig.subplots(1, len(METRICS))
    weights = sorted({s.weight for s in summaries} | set(paper or {}))
    runs = sorted({s.runs for s in summaries})
    for i, (ax, metric) in enumerate(zip(axes, METRICS, strict=True)):
        rows = [s for s in summaries if s.mean[metric] is not None]
        ax.errorbar(
            [s.weight for s in rows], [s.mean[metric] for s in rows],
            yerr=[s.std[metric] or 0.0 for s in rows],
            color=OURS_COLOUR, marker="o", markersize=5, linewidth=1.5, capsize=4,
            label=f"trailmap, {route} (mean ± std, {'/'.join(map(str, runs))} "
                  f"run{'s' if runs != [1] else ''} per w)",
        )
        if paper:
            pw = sorted(paper)
            ax.plot(pw, [paper[w][i] for w in pw], color=PAPER_COLOUR, marker="s",
                    markersize=6, markerfacecolor="none", linestyle="--", linewidth=1.0,
                    label="paper, Table I (simulation, mean of 5 runs)")
        ax.set_title(METRIC_TITLES[metric])
        ax.set_xlabel("semantic weight w")
        ax.set_ylabel(METRIC_LABELS[metric])
        ax.set_xticks(weights, [f"{w:g}" for w in weights])
        ax.set_xlim(min(weights, default=0.0) - 0.08, max(weights, default=1.0) + 0.08)
        ax.yaxis.set_major_locator(MaxNLocator(nbins=6))
        ax.grid(True, color="#dddddd", linewidth=0.6)
    handles, labels = axes[0].get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda k: not labels[k].startswith("trailmap"))
    handles, labels = [handles[k] for k in order], [labels[k] for k in order]
    fig.legend(handles, labels, loc="outside upper center", ncols=len(handles), frameon=False)
    return fig
