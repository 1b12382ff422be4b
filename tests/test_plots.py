"""The sweep's metrics chart (matplotlib, Agg): labelled axes with ticks, error bars, the
paper's values as a second series, a legend that overlaps no panel, the same bytes each time."""

from __future__ import annotations

import itertools

import cv2
import numpy as np

from trailmap.evaluation.plots import figure_png, sweep_metrics_figure, sweep_metrics_png
from trailmap.evaluation.sweep import METRICS, PAPER_TABLE_I, SweepSummary


def _summaries(weights=(0.0, 0.25, 0.5, 0.75, 1.0)) -> list[SweepSummary]:
    return [SweepSummary(route="path1", weight=w, runs=5, failed=0, reached=5, collisions=0,
                         mean={"time_s": 110 + 20 * w, "distance_m": 140 + 5 * w,
                               "on_trail_pct": 30 + 40 * w},
                         std={"time_s": 5.0, "distance_m": 3.0, "on_trail_pct": 4.0})
            for w in weights]


def test_every_panel_is_labelled_with_ticks_and_nothing_overlaps():
    fig = sweep_metrics_figure(_summaries(), "path1", PAPER_TABLE_I["path1"])
    fig.canvas.draw()  # the Agg canvas lays out and renders
    renderer = fig.canvas.get_renderer()
    axes = fig.get_axes()
    assert len(axes) == len(METRICS)
    (legend,) = fig.legends
    assert [t.get_text().split(",")[0] for t in legend.get_texts()] == ["trailmap", "paper"]
    box = legend.get_window_extent(renderer)
    for ax in axes:
        assert ax.get_xlabel() == "semantic weight w" and ax.get_ylabel()
        assert [t.get_text() for t in ax.get_xticklabels()] == ["0", "0.25", "0.5", "0.75", "1"]
        assert sum(bool(t.get_text()) for t in ax.get_yticklabels()) >= 3
        assert not box.overlaps(ax.get_tightbbox(renderer))  # legend clear of axes and labels
        assert len(ax.containers) == 1  # the error bars
        (_, caps, bars) = ax.containers[0]
        assert len(caps) == 2 and len(bars) == 1
    for a, b in itertools.pairwise(axes):
        assert not a.get_tightbbox(renderer).overlaps(b.get_tightbbox(renderer))


def test_png_is_drawn_and_repeatable():
    data = sweep_metrics_png(_summaries(), "path1", PAPER_TABLE_I["path1"])
    assert data == sweep_metrics_png(_summaries(), "path1", PAPER_TABLE_I["path1"])
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (420, 1200, 3)
    red = (img[..., 2] > 180) & (img[..., 1] < 80) & (img[..., 0] < 80)  # the paper's series
    assert red.sum() > 200


def test_a_route_without_paper_values_has_one_series():
    fig = sweep_metrics_figure(_summaries((0.0, 1.0)), "mine", None)
    figure_png(fig)
    (legend,) = fig.legends
    assert len(legend.get_texts()) == 1
    assert [t.get_text() for t in fig.get_axes()[0].get_xticklabels()] == ["0", "1"]
