"""Top-down PNG rendering of a plan with cv2."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from trailmap.classes import CLASS_NAMES, color_lut_rgb
from trailmap.planning.params import PlannerParams
from trailmap.planning.render import render_plan, render_plan_png, traversability_lut_bgr
from trailmap.planning.rrt_star import plan_path
from trailmap.planning.waypoints import plan_waypoints


def small_map():
    xs = np.arange(0, 20, 0.1)
    ys = np.arange(0, 10, 0.1)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    t = np.where(np.abs(pts[:, 1] - 5) < 1.0, 1.0, 0.5)
    labels = np.where(np.abs(pts[:, 1] - 5) < 1.0, 2, 0).astype(np.uint8)
    rock = np.hypot(pts[:, 0] - 10, pts[:, 1] - 8) < 0.8
    t[rock] = 0.0
    labels[rock] = 1
    return pts, t, labels


def px(img_h, lo, res, x, y):
    return int((x - lo[0]) / res), int((lo[1] + (img_h - 1) * res - y) / res)


def test_render_plan_png_writes_map_path_and_scale(tmp_path):
    pts, t, labels = small_map()
    plan = plan_path(
        pts,
        t,
        (1, 5),
        (19, 5),
        PlannerParams(max_iterations=1500, time_budget_s=None),
        labels=labels,
    )
    sched = plan_waypoints(plan.path, plan.path_traversability)
    out = tmp_path / "plan.png"
    with_tree = render_plan(out, plan, sched, resolution_m=0.05)
    assert out.exists()
    back = cv2.imread(str(out))
    np.testing.assert_array_equal(back, with_tree)
    img = render_plan(None, plan, sched, resolution_m=0.05, draw_tree=False)
    # the tree greys the map where it runs (blended), and only there
    changed = np.any(with_tree != img, axis=-1)
    assert changed.sum() > 500
    towards_grey = np.abs(with_tree[changed] - 150.0).mean() < np.abs(img[changed] - 150.0).mean()
    assert towards_grey
    assert np.abs(with_tree[changed] - img[changed].astype(float)).max() > 20
    # size: map extent plus margins at 0.05 m / px
    assert abs(img.shape[1] - (19.9 + 4) / 0.05) <= 3
    map_rows = round((9.9 + 4) / 0.05) + 1
    assert map_rows < img.shape[0] <= map_rows + 200  # plus the footer (scale, axes, legend)
    assert np.all(img[-2, -50:] == 255)
    footer = img[map_rows:]
    # the legend explains the picture: the colour bar runs from T = 0 to T = 1, and the path's
    # and the tree's colours are in it
    lut = traversability_lut_bgr()
    for colour in (lut[0], lut[255], (200, 60, 0), (150, 150, 150)):
        assert np.all(footer == np.asarray(colour, np.uint8), axis=-1).any(), colour
    lut = traversability_lut_bgr()
    # the rock centre shows the T = 0 colour, a grass corner the T = 0.5 colour
    margin = 2.0
    r, c = int((margin + 10 - 8 + 0.1) / 0.05), int((margin + 10) / 0.05)
    np.testing.assert_array_equal(img[r, c], lut[0])
    r, c = int((margin + 9.9 - 1.0) / 0.05), int((margin + 1.0) / 0.05)
    np.testing.assert_array_equal(img[r, c], lut[128])
    # the path is drawn thick in its colour along y = 5
    path_px = np.all(img == (200, 60, 0), axis=-1)
    assert path_px.sum() > 3 * (18 / 0.05)
    # a scale bar: black pixels in the bottom-left corner
    corner = img[-40:, :200]
    assert np.all(corner == 0, axis=-1).sum() > 50


def test_render_labels_colours_and_errors(tmp_path):
    pts, t, labels = small_map()
    img = render_plan_png(
        None, pts, labels=labels, colour_by="labels", resolution_m=0.1, margin_m=1.0
    )
    lut = color_lut_rgb()[:, ::-1]
    # size: map extent plus 1 m margins at 0.1 m / px, then the scale-bar footer
    assert abs(img.shape[1] - (19.9 + 2) / 0.1) <= 3
    map_rows = round((9.9 + 2) / 0.1) + 1
    assert map_rows < img.shape[0] <= map_rows + 200
    # the class legend shows the colour of each class on the map, and no other class
    footer = img[map_rows:]
    for cid in range(len(CLASS_NAMES)):
        shown = np.all(footer == lut[cid], axis=-1).any()
        assert shown == (cid in set(np.unique(labels).tolist())), cid
    # trail pixel at (5, 5) and grass at (5, 1)
    r = int((1.0 + 9.9 - 5.0) / 0.1)
    np.testing.assert_array_equal(img[r, int((1.0 + 5.0) / 0.1)], lut[2])
    r = int((1.0 + 9.9 - 1.0) / 0.1)
    np.testing.assert_array_equal(img[r, int((1.0 + 5.0) / 0.1)], lut[0])
    with pytest.raises(ValueError, match="labels"):
        render_plan_png(None, pts, traversability=t, colour_by="labels")
    with pytest.raises(ValueError, match="resolution"):
        render_plan_png(None, pts, traversability=t, resolution_m=0)


def test_the_picture_is_sized_to_the_map():
    """Without a resolution the longer side has about 1200 px, whatever the map's extent."""
    pts, t, _ = small_map()
    for factor in (1.0, 3.0, 20.0):  # 20 m to 400 m across
        img = render_plan_png(None, pts * factor, traversability=t, margin_m=0.0)
        assert 1150 <= img.shape[1] <= 1250, (factor, img.shape)


def test_render_caps_image_size():
    pts, t, _ = small_map()
    img = render_plan_png(None, pts, traversability=t, resolution_m=0.001, max_side_px=800)
    assert max(img.shape[:2]) <= 802
