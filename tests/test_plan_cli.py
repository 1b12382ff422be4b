"""`trailmap plan` end to end on crafted map folders: outputs, MCAP contents, errors."""

from __future__ import annotations

import json
from itertools import pairwise
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from typer.testing import CliRunner

from trailmap.cli import app
from trailmap.io.mapfile import load_map, save_map
from trailmap.planning.follower import follow_path
from trailmap.planning.params import FollowerParams, PlannerParams
from trailmap.planning.render import render_plan
from trailmap.planning.rrt_star import EmptyMapError
from trailmap.planning.stage import on_trail_fraction, run_plan
from trailmap.types import TraversabilityMap

runner = CliRunner()
STAMP = 1_700_000_000_000_000_000
ITERATIONS = 2000
SEED = 7
TRUNK_X = 20.0
GAP_Y = 6.0  # the trunk spans y < GAP_Y; the gap is above it
ROCK = (30.0, -6.0)

TYPES = {
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/trailmap/map": "sensor_msgs/msg/PointCloud2",
    "/trailmap/waypoints": "nav_msgs/msg/Path",
    "/trailmap/path": "nav_msgs/msg/Path",
    "/trailmap/rrt_tree": "visualization_msgs/msg/MarkerArray",
    "/way_point": "geometry_msgs/msg/PointStamped",
    "/trailmap/robot": "geometry_msgs/msg/PoseStamped",
}


def grid(x0, x1, y0, y1, spacing=0.2) -> np.ndarray:
    xs = np.arange(x0, x1 + 1e-9, spacing)
    ys = np.arange(y0, y1 + 1e-9, spacing)
    gx, gy = np.meshgrid(xs, ys)
    return np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]


def make_map(
    pts: np.ndarray, trail: np.ndarray, obstacle: np.ndarray, start=(1.0, 0.0, 0.0)
) -> TraversabilityMap:
    """Trail: Cs = Cg = 0 (class 2); grass: Cs = 0.6, Cg = 0 (class 0); obstacles: Cs = Cg = 1
    (class 5, tree trunk)."""
    cs = np.where(trail, 0.0, 0.6)
    cg = np.zeros(len(pts))
    labels = np.where(trail, 2, 0).astype(np.uint8)
    cs[obstacle], cg[obstacle], labels[obstacle] = 1.0, 1.0, 5
    pose = None
    if start is not None:
        pose = np.eye(4)
        pose[:3, 3] = start
    return TraversabilityMap(
        pts, cs, cg, labels, np.ones(len(pts), np.int32), weight=0.75, start=pose
    )


def trail_map(gap: bool = True) -> TraversabilityMap:
    """40 m x 20 m: a trail along y = 0 in grass, a trunk across it at x = 20 (with a gap at
    y > 6 unless ``gap`` is False) and a rock of radius 2 m at (30, -6)."""
    pts = grid(0, 40, -10, 10)
    x, y = pts[:, 0], pts[:, 1]
    trail = np.abs(y) < 1.0
    trunk = np.abs(x - TRUNK_X) < 0.3
    if gap:
        trunk &= y < GAP_Y
    rock = np.hypot(x - ROCK[0], y - ROCK[1]) < 2.0
    return make_map(pts, trail, trunk | rock)


def detour_map() -> TraversabilityMap:
    """A trail that leaves the straight line for a U-shaped detour (x 10..30 up to y = 6):
    at w = 0 (geometry only) the grass shortcut is as good as trail, at w = 1 it is not."""
    pts = grid(0, 40, -4, 10)
    x, y = pts[:, 0], pts[:, 1]
    trail = (np.abs(y) < 1) & ((x < 11) | (x > 29))
    trail |= (np.abs(x - 10) < 1) & (y > -1) & (y < 7)
    trail |= (np.abs(x - 30) < 1) & (y > -1) & (y < 7)
    trail |= (np.abs(y - 6) < 1) & (x > 9) & (x < 31)
    return make_map(pts, trail, np.zeros(len(pts), bool), start=(2.0, 0.0, 0.0))


def plan_args(map_dir: Path, out: Path, *extra: str, seed: int = SEED) -> list[str]:
    return [
        "plan", "--map", str(map_dir), "--out", str(out), "--iterations", str(ITERATIONS),
        "--seed", str(seed), *extra,
    ]  # fmt: skip


def read_mcap(path: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log time ns, message)] via rosbags' AnyReader."""
    out: dict[str, list[tuple[int, object]]] = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == TYPES
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    return out


def raw_messages(path: Path) -> list[tuple[str, int, int, bytes]]:
    with open(path, "rb") as f:
        return [
            (ch.topic, m.log_time, m.publish_time, bytes(m.data))
            for _, ch, m in make_reader(f).iter_messages(log_time_order=True)
        ]


def ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def xyz(p) -> list[float]:
    return [p.x, p.y, p.z]


def one_error_line(result) -> str:
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    lines = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, result.output
    return lines[0]


@pytest.fixture(scope="module")
def map_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("plan") / "map"
    return save_map(trail_map(), folder, stamp_ns=STAMP)


@pytest.fixture(scope="module")
def planned(map_dir):
    out = map_dir.parent / "run1"
    result = runner.invoke(app, plan_args(map_dir, out, "--goal", "38", "0", "0"))
    assert result.exit_code == 0, result.output
    return result, out


@pytest.fixture(scope="module")
def direct(map_dir):
    """The same plan through the API (iteration-bound, so identical to the CLI's)."""
    params = PlannerParams(max_iterations=ITERATIONS, time_budget_s=None, seed=SEED)
    return run_plan(load_map(map_dir), (38.0, 0.0, 0.0), planner=params, stamp_ns=STAMP)


def test_plan_writes_outputs_and_prints_a_summary(planned):
    result, out = planned
    for name in ("plan.mcap", "plan.png", "plan.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0
        assert f"{name}" in result.output
    for label in ("path length", "on trail", "estimated time", "cost", "iterations",
                  "first solution", "stop reason"):  # fmt: skip
        assert label in result.output
    text = (out / "plan.json").read_text()
    summary = json.loads(text)
    assert text == json.dumps(summary, indent=1) + "\n"
    assert not list(out.glob(".*.tmp"))  # the atomic writes left no temporary files
    assert summary["reached"] and summary["stop_reason"] == "iterations"
    assert summary["iterations"] == ITERATIONS and summary["weight"] == 0.75
    assert summary["start_query"] == [1.0, 0.0, 0.0]  # the map's start pose
    assert np.linalg.norm(np.subtract(summary["goal"], (38, 0, 0))) < 0.5
    # the trunk blocks the trail below y = 6: the route crosses x = 20 through the gap
    path = np.asarray(summary["waypoints"])
    cross = np.flatnonzero(np.diff(np.sign(path[:, 0] - TRUNK_X)) != 0)
    assert len(cross) >= 1
    assert np.all(np.maximum(path[cross, 1], path[cross + 1, 1]) > GAP_Y - 1.0)
    assert 0.2 < summary["on_trail_fraction"] < 0.95


def test_plan_mcap_topics_types_and_frames(planned):
    _, out = planned
    msgs = read_mcap(out / "plan.mcap")
    with open(out / "plan.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = [(ch.topic, dec) for _, ch, _, dec in reader.iter_decoded_messages()]
    assert {t for t, _ in decoded} == set(TYPES)
    assert sum(len(v) for v in msgs.values()) == len(decoded)
    for topic, items in msgs.items():
        for t, m in items:
            if topic == "/tf_static":
                tf = m.transforms[0]
                assert (tf.header.frame_id, tf.child_frame_id) == ("map", "odom")
                assert tf.transform.rotation.w == 1.0 and ns(tf.header.stamp) == STAMP
            elif topic == "/trailmap/rrt_tree":
                assert {mk.header.frame_id for mk in m.markers} == {"map"}
            else:
                assert m.header.frame_id == "map"
                assert ns(m.header.stamp) == t  # log time = header.stamp
    cloud = msgs["/trailmap/map"][0][1]
    assert cloud.width == len(trail_map()) and cloud.point_step * cloud.width == len(cloud.data)
    assert {f.name for f in cloud.fields} >= {
        "x", "y", "z", "semantic_cost", "geometric_cost", "label", "traversability",
        "observations", "rgb",
    }  # fmt: skip


def test_way_points_follow_the_receding_horizon_schedule(planned, direct):
    _, out = planned
    msgs = read_mcap(out / "plan.mcap")
    sched = direct.schedule
    wps = sched.points
    way = msgs["/way_point"]
    stamps = np.array([ns(m.header.stamp) for _, m in way])
    assert len(way) == len(wps) >= 5
    assert np.all(np.diff(stamps) > 0)
    np.testing.assert_array_equal(stamps, direct.send_stamps_ns)
    np.testing.assert_allclose((stamps - STAMP) * 1e-9, sched.send_times_s, atol=1e-6)
    assert stamps[-1] - STAMP < direct.time_s * 1e9  # the goal goes out before arrival
    np.testing.assert_allclose([xyz(m.point) for _, m in way], wps)
    # the Path of the waypoints: the same points, each stamped with its send time
    ((t_path, path_msg),) = msgs["/trailmap/waypoints"]
    assert t_path == STAMP
    np.testing.assert_allclose([xyz(p.pose.position) for p in path_msg.poses], wps)
    np.testing.assert_array_equal([ns(p.header.stamp) for p in path_msg.poses], stamps)
    for p in path_msg.poses:
        q = p.pose.orientation
        assert q.x == 0.0 and q.y == 0.0 and q.z**2 + q.w**2 == pytest.approx(1.0)
    # the dense path, start to goal
    ((_, dense),) = msgs["/trailmap/path"]
    np.testing.assert_allclose([xyz(p.pose.position) for p in dense.poses], direct.plan.path)
    dense_t = [ns(p.header.stamp) for p in dense.poses]
    assert dense_t[0] == STAMP and np.all(np.diff(dense_t) > 0)
    # the robot when each waypoint goes out: at the start first, then moving towards the goal
    robot = msgs["/trailmap/robot"]
    assert [t for t, _ in robot] == stamps.tolist()
    pos = np.array([xyz(m.pose.position) for _, m in robot])
    np.testing.assert_allclose(pos, sched.robot_positions)
    np.testing.assert_allclose(pos[0], direct.plan.start)
    assert np.all(np.diff(sched.robot_arc_m) >= 0) and sched.robot_arc_m[-1] > 20.0


def test_tree_markers(planned, direct):
    _, out = planned
    ((_, array),) = read_mcap(out / "plan.mcap")["/trailmap/rrt_tree"]
    by_ns = {m.ns: m for m in array.markers}
    tree, path, wps = by_ns["rrt_tree"], by_ns["path"], by_ns["waypoints"]
    assert (tree.type, path.type, wps.type) == (5, 4, 7)  # LINE_LIST, LINE_STRIP, SPHERE_LIST
    n_tree = len(direct.plan.tree_vertices)
    assert n_tree > 100 and len(tree.points) == 2 * (n_tree - 1)
    np.testing.assert_allclose(
        [xyz(p) for p in tree.points], direct.plan.tree_edges().reshape(-1, 3)
    )
    np.testing.assert_allclose([xyz(p) for p in path.points], direct.plan.path)
    np.testing.assert_allclose([xyz(p) for p in wps.points], direct.schedule.points)
    for m in array.markers:
        assert m.action == 0 and m.color.a > 0 and m.pose.orientation.w == 1.0
        assert m.scale.x > 0 or m.type == 9
    assert len([m for m in array.markers if m.type == 9]) == len(direct.schedule.points)


def test_plan_png_is_the_rendered_plan(planned, direct):
    _, out = planned
    img = cv2.imread(str(out / "plan.png"), cv2.IMREAD_COLOR)
    assert img is not None
    expected = render_plan(None, direct.plan, direct.schedule)
    assert img.shape == expected.shape
    assert abs(img.shape[1] - 44 / 0.1) < 5  # 40 m + 2 m margins at 0.1 m per pixel
    assert np.array_equal(img, expected)


def test_same_seed_same_messages_other_seed_other_tree(planned, map_dir):
    _, out = planned
    again = map_dir.parent / "run1_again"
    result = runner.invoke(app, plan_args(map_dir, again, "--goal", "38", "0", "0"))
    assert result.exit_code == 0, result.output
    first, second = raw_messages(out / "plan.mcap"), raw_messages(again / "plan.mcap")
    assert first == second
    other = map_dir.parent / "run1_seed8"
    result = runner.invoke(app, plan_args(map_dir, other, "--goal", "38", "0", "0", seed=8))
    assert result.exit_code == 0, result.output
    tree_a = [d for t, *_, d in first if t == "/trailmap/rrt_tree"]
    tree_b = [d for t, *_, d in raw_messages(other / "plan.mcap") if t == "/trailmap/rrt_tree"]
    assert tree_a != tree_b


def test_out_defaults_to_a_plan_folder_beside_the_map(tmp_path):
    folder = save_map(trail_map(), tmp_path / "map")
    result = runner.invoke(
        app, ["plan", "--map", str(folder), "--goal", "10", "0", "0", "--iterations", "400"]
    )
    assert result.exit_code == 0, result.output
    plan = tmp_path / "plan"
    assert (plan / "plan.mcap").is_file() and (plan / "plan.png").is_file()
    assert f"wrote {plan / 'plan.json'}" in " ".join(result.output.split())
    assert not (folder / "plan.json").exists()  # a rebuilt map folder loses no plan
    assert len(load_map(folder)) == len(trail_map())  # the map is untouched


def test_plan_refuses_an_output_folder_that_is_not_a_plan(tmp_path):
    folder = save_map(trail_map(), tmp_path / "map")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("keep me")
    result = runner.invoke(app, ["plan", "--map", str(folder), "--goal", "10", "0", "0",
                                 "--iterations", "400", "--out", str(tmp_path / "mine")])
    assert result.exit_code == 2 and "is not a trailmap plan folder" in result.output
    assert (tmp_path / "mine" / "thesis.tex").read_text() == "keep me"


def test_weight_changes_the_route(tmp_path):
    folder = save_map(detour_map(), tmp_path / "map")
    runs = {}
    for w in ("0", "1"):
        out = tmp_path / f"w{w}"
        result = runner.invoke(app, plan_args(folder, out, "--goal", "38", "0", "0",
                                              "--weight", w))  # fmt: skip
        assert result.exit_code == 0, result.output
        runs[w] = json.loads((out / "plan.json").read_text())
        assert runs[w]["weight"] == float(w)
    geometry_only, semantics_only = runs["0"], runs["1"]
    # w = 0: all ground is equally good, so the straight grass shortcut
    assert max(p[1] for p in geometry_only["waypoints"]) < 2.0
    assert geometry_only["length_m"] < 38.0
    # w = 1: grass costs, so the trail's detour
    assert max(p[1] for p in semantics_only["waypoints"]) > 4.0
    assert semantics_only["on_trail_fraction"] > geometry_only["on_trail_fraction"] + 0.3
    # the map's own w (0.75) was not changed by either run
    assert load_map(folder).weight == 0.75


def test_unreachable_goal_exits_3_with_partial_outputs(tmp_path):
    folder = save_map(trail_map(gap=False), tmp_path / "map")
    out = tmp_path / "out"
    result = runner.invoke(app, plan_args(folder, out, "--goal", "38", "0", "0"))
    assert result.exit_code == 3, result.output
    line = one_error_line(result)
    assert "not reached" in line and "partial path" in line
    assert (out / "plan.mcap").is_file() and (out / "plan.png").is_file()
    summary = json.loads((out / "plan.json").read_text())
    assert not summary["reached"] and summary["distance_to_goal_m"] > 15.0
    assert max(p[0] for p in summary["waypoints"]) < TRUNK_X  # stays on the start's side
    assert len(read_mcap(out / "plan.mcap")["/way_point"]) == len(summary["waypoints"])


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("missing map", "map not found"),
        ("goal off map", "off the map"),
        ("goal in obstacle", "goal (30.00, -6.00, 0.00) is inside an obstacle (T = 0)"),
        ("start in obstacle", "start (30.00, -6.00, 0.00) is inside an obstacle (T = 0)"),
        ("empty map", "no points"),
        ("no start", "--start"),
        ("impassable map", "no map point is traversable"),
    ],
)
def test_errors_are_one_line(tmp_path, map_dir, case, message):
    folder, goal, extra = map_dir, ["38", "0", "0"], []
    if case == "missing map":
        folder = tmp_path / "nowhere"
    elif case == "goal off map":
        goal = ["60", "0", "0"]
    elif case == "goal in obstacle":
        goal = [str(ROCK[0]), str(ROCK[1]), "0"]
    elif case == "start in obstacle":
        extra = ["--start", str(ROCK[0]), str(ROCK[1]), "0"]
    elif case == "empty map":
        e = np.zeros(0)
        empty = TraversabilityMap(np.zeros((0, 3)), e, e, e.astype(np.uint8), e.astype(np.int32))
        folder = save_map(empty, tmp_path / "empty")
    elif case == "no start":
        m = trail_map()
        folder = save_map(make_map(m.points, m.labels == 2, m.labels == 5, start=None),
                          tmp_path / "nostart")  # fmt: skip
    elif case == "impassable map":
        pts = grid(0, 5, 0, 5)
        folder = save_map(make_map(pts, np.zeros(len(pts), bool), np.ones(len(pts), bool)),
                          tmp_path / "rocks")  # fmt: skip
        goal = ["4", "4", "0"]
    out = tmp_path / "out"
    result = runner.invoke(app, [*plan_args(folder, out, "--goal", *goal), *extra])
    assert result.exit_code == 2, result.output
    line = one_error_line(result)
    assert message in line, line
    assert not (out / "plan.mcap").exists()


def test_empty_map_raises_empty_map_error():
    e = np.zeros(0)
    empty = TraversabilityMap(np.zeros((0, 3)), e, e, e.astype(np.uint8), e.astype(np.int32))
    with pytest.raises(EmptyMapError, match="no points"):
        run_plan(empty, (1.0, 0.0, 0.0), start=(0.0, 0.0, 0.0))


def test_bad_options_are_refused():
    result = runner.invoke(app, ["plan", "--goal", "1", "2", "--weight", "0.5"])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "Invalid value for '--goal'" in result.output  # "--weight" is no number
    result = runner.invoke(app, ["plan", "--goal", "1", "2", "3", "--weight", "1.5"])
    assert result.exit_code != 0 and "Invalid value for '--weight'" in result.output


def test_config_sections_apply_and_options_win(tmp_path):
    folder = save_map(trail_map(), tmp_path / "map", stamp_ns=STAMP)
    cfg = tmp_path / "plan.yaml"
    cfg.write_text(
        "planner:\n  max_iterations: 300\n  time_budget_s: null\n  seed: 5\n"
        "follower:\n  max_speed_mps: 0.5\n"
    )
    base = ["plan", "--map", str(folder), "--goal", "10", "0", "0", "--config", str(cfg)]
    result = runner.invoke(app, [*base, "--out", str(tmp_path / "cfg")])
    assert result.exit_code == 0, result.output
    from_cfg = json.loads((tmp_path / "cfg" / "plan.json").read_text())
    assert (from_cfg["iterations"], from_cfg["seed"]) == (300, 5)
    assert from_cfg["stop_reason"] == "iterations"
    # explicit options override the config's planner section; its follower section stays
    result = runner.invoke(
        app, [*base, "--out", str(tmp_path / "opt"), "--iterations", "400", "--seed", "9"]
    )
    assert result.exit_code == 0, result.output
    assert "seed 9" in result.output
    from_opt = json.loads((tmp_path / "opt" / "plan.json").read_text())
    assert (from_opt["iterations"], from_opt["seed"]) == (400, 9)
    slow = FollowerParams(max_speed_mps=0.5)
    direct = run_plan(
        load_map(folder),
        (10.0, 0.0, 0.0),
        planner=PlannerParams(max_iterations=400, time_budget_s=None, seed=9),
        follower=slow,
        stamp_ns=STAMP,
    )
    expected = direct.summary()
    for key in ("waypoints", "send_times_s", "estimated_time_s", "length_m", "cost"):
        assert from_opt[key] == expected[key], key
    fast = follow_path(direct.plan.path, direct.plan.path_traversability).total_time_s
    assert from_opt["estimated_time_s"] > 1.5 * fast  # half the top speed
    # a bad config value is one error line, before any planning
    cfg.write_text("planner:\n  max_iterations: 0\n")
    result = runner.invoke(app, [*base, "--out", str(tmp_path / "bad")])
    assert result.exit_code == 2, result.output
    assert "max_iterations" in one_error_line(result)
    assert not (tmp_path / "bad").exists()


def test_on_trail_fraction_by_length():
    pts = grid(0, 10, -1, 1)
    labels = np.where(pts[:, 0] < 2.5, 2, np.where(pts[:, 0] < 5, 7, 0))  # trail, rough, grass
    path = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    assert on_trail_fraction(path, pts, labels) == pytest.approx(0.5, abs=0.02)
    assert on_trail_fraction(path[:1], pts, labels) == 1.0


def test_the_prepared_planning_map_is_cached_and_improvements_are_reported(tmp_path):
    from trailmap.config import load_config
    from trailmap.pipeline import Pipeline

    folder = save_map(trail_map(), tmp_path / "map")
    cfg = load_config().with_options(planner__max_iterations=400)
    costs: list[float] = []
    first = Pipeline(cfg, cache=tmp_path / "cache")
    first.plan(folder, (10, 0, 0), out_dir=tmp_path / "p1",
               on_improve=lambda cost, path, t: costs.append(cost))
    assert first.counters["planning"].computed == 1 and first.counters["planning"].cached == 0
    assert costs and all(b <= a for a, b in pairwise(costs))
    again = Pipeline(cfg, cache=tmp_path / "cache")
    again.plan(folder, (10, 0, 0), out_dir=tmp_path / "p2")
    assert again.counters["planning"].cached == 1 and again.counters["planning"].computed == 0
    a = json.loads((tmp_path / "p1" / "plan.json").read_text())
    b = json.loads((tmp_path / "p2" / "plan.json").read_text())
    assert a["waypoints"] == b["waypoints"]  # same seed and iterations: same plan from cache
    other_w = Pipeline(cfg, cache=tmp_path / "cache")
    other_w.plan(folder, (10, 0, 0), weight=0.2, out_dir=tmp_path / "p3")
    assert other_w.counters["planning"].computed == 1  # T(w) changed: prepared again
