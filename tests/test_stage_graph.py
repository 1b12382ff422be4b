"""The stage graph: each stage declared once, and the keys, the downstream map, ``force``
validation and the docs' stage table derived from the declarations; the ground-truth
interface the pipeline judges through; core errors naming config keys."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from trailmap.config import PipelineConfig
from trailmap.errors import ConfigKeyError
from trailmap.evaluation import ground_truth
from trailmap.pipeline import GRAPH, Pipeline, StageDecl
from trailmap.pipeline.graph import Codec, KeyInputs, StageGraph
from trailmap.pipeline.keys import graph_keys
from trailmap.robot import load_profile

REPO = Path(__file__).resolve().parents[1]
SMALL = REPO / "data" / "samples" / "small" / "trail_small.mcap"
CFG = PipelineConfig.model_validate({"segmenter": {"backend": "labels"}})
INPUTS = KeyInputs(
    digests={"/rgb": "a" * 32, "/depth": "b" * 32, "/lidar": "c" * 32, "/odom": "d" * 32},
    roles={"rgb": "/rgb", "depth": "/depth", "lidar": "/lidar", "odometry": "/odom"},
    pose_digests={"pose:/odom": "d" * 32}, profile=load_profile(), recover=False,
    source={"pose_source": None, "lidar_model": None},
)
TOY = StageDecl(
    "toy", 1, "the map at w -> a toy summary", Codec(lambda x: x, lambda x: x), "maps",
    upstream=("map",), config=("fusion",),
    key_parts=lambda cfg, _inputs: {"weight": cfg.fusion.weight},
)
BUILD = ("perception", "terrain", "fusion", "registration", "map")


def test_the_declared_graph_gives_the_downstream_map_it_always_had():
    expected = {
        "perception": ("perception", "fusion", "map", "planning"),
        "terrain": ("terrain", "fusion", "registration", "map", "planning"),
        "fusion": ("fusion", "map", "planning"),
        "registration": ("registration", "map", "planning"),
        "map": ("map", "planning"),
        "planning": ("planning",),
    }
    assert {s: GRAPH.downstream(s) for s in GRAPH.names} == expected
    assert GRAPH.names == (*BUILD, "planning")


def test_a_toy_stage_is_one_declaration():
    graph = GRAPH.with_stage(TOY)
    assert "toy" not in GRAPH and graph.names == (*GRAPH.names, "toy")
    # its key: everything upstream is keyed as before, the toy's own key follows its inputs
    keys = graph_keys(graph, CFG, INPUTS, ("toy",))
    assert list(keys) == [*BUILD, "toy"]
    assert {k: v for k, v in keys.items() if k != "toy"} == graph_keys(GRAPH, CFG, INPUTS, BUILD)
    reweighted = graph_keys(graph, CFG.with_options(fusion__weight=0.3), INPUTS, ("toy",))
    assert reweighted["toy"] != keys["toy"] and reweighted["map"] == keys["map"]
    coarser = graph_keys(graph, CFG.with_options(mapping__voxel_size_m=0.2), INPUTS, ("toy",))
    assert coarser["toy"] != keys["toy"] and coarser["perception"] == keys["perception"]
    # a version bump changes its key only
    bumped = graph_keys(graph.with_stage(dataclasses.replace(TOY, version=2)), CFG, INPUTS,
                        ("toy",))
    assert [k for k in keys if bumped[k] != keys[k]] == ["toy"]
    # downstream invalidation and --force
    assert "toy" in graph.downstream("terrain") and "toy" in graph.downstream("perception")
    assert "toy" not in graph.downstream("planning")
    assert graph.expand_force(["registration"]) == {"registration", "map", "planning", "toy"}
    assert graph.expand_force(["toy"]) == {"toy"}
    with pytest.raises(ConfigKeyError, match=r"force nope: not a stage; use one of .*toy"):
        graph.expand_force(["nope"])
    assert Pipeline(CFG, graph=graph, force=["toy"]).force == {"toy"}
    with pytest.raises(ConfigKeyError, match="force toy: not a stage"):
        Pipeline(CFG, force=["toy"])
    assert "| toy | 1 | map | - | fusion | inputs | one (maps) |" in graph.markdown_table()


def test_a_stage_must_follow_what_it_reads():
    with pytest.raises(ValueError, match="reads map, which is not declared before it"):
        StageGraph([TOY])
    with pytest.raises(ValueError, match="declared twice"):
        StageGraph([*GRAPH, GRAPH["map"]])


def test_keys_follow_the_log_and_the_config_sections_each_stage_reads():
    keys = graph_keys(GRAPH, CFG, INPUTS, BUILD)
    lidar = dataclasses.replace(INPUTS, digests={**INPUTS.digests, "/lidar": "e" * 32})
    moved = graph_keys(GRAPH, CFG, lidar, BUILD)
    assert [s for s in BUILD if moved[s] != keys[s]] == ["terrain", "fusion", "registration",
                                                         "map"]
    icp = graph_keys(GRAPH, CFG.with_options(mapping__registration__enabled=False), INPUTS,
                     BUILD)
    # the terrain stage keeps the registration's scan sample, not its other settings
    assert [s for s in BUILD if icp[s] != keys[s]] == ["registration", "map"]
    assert graph_keys(GRAPH, CFG.with_options(fusion__weight=0.1), INPUTS, BUILD) == keys


def test_the_docs_stage_table_is_generated_from_the_declarations():
    text = (REPO / "docs" / "pipeline.md").read_text()
    begin, end = "<!-- stage table: begin -->\n", "<!-- stage table: end -->"
    assert begin in text and end in text
    table = text.split(begin, 1)[1].split(end, 1)[0]
    assert table == GRAPH.markdown_table(), (
        "docs/pipeline.md's stage table is stale: paste GRAPH.markdown_table() between its "
        "markers")


def test_core_errors_name_config_keys_and_the_cli_names_flags(tmp_path):
    from trailmap.cli.common import CONFIG_FLAGS

    err = ConfigKeyError("{sweep.weights} 1.5: every weight must lie in [0, 1]")
    assert str(err) == "sweep.weights 1.5: every weight must lie in [0, 1]"
    assert err.keys == ("sweep.weights",)
    assert err.render(CONFIG_FLAGS) == "--weights 1.5: every weight must lie in [0, 1]"
    with Pipeline(CFG) as pipe, pytest.raises(ConfigKeyError) as raised:
        pipe.sweep(tmp_path / "nothing", tmp_path / "out", weights=[0.5, 1.5])
    assert str(raised.value).startswith("sweep.weights 1.5:")
    assert set(raised.value.keys) <= set(CONFIG_FLAGS)


def test_the_pipeline_finds_ground_truth_through_the_evaluation_interface(monkeypatch):
    from trailmap.sim.truth import GroundTruth

    assert isinstance(ground_truth.find_truth(SMALL), GroundTruth)  # the simulator's
    assert ground_truth.find_truth(REPO / "README.md") is None

    class Survey:
        """A source that knows one recording and a straight route."""

        path = Path("survey")

        def find(self, log):
            return self if Path(log).name == "survey.mcap" else None

        def route(self, truth, name):
            return np.array([[0.0, 0.0], [1.0, 0.0]]) if truth is self else None

    monkeypatch.setattr(ground_truth, "_REGISTERED", [])
    survey = Survey()
    ground_truth.register_source(survey)
    assert ground_truth.find_truth(Path("x") / "survey.mcap") is survey
    np.testing.assert_array_equal(ground_truth.route_polyline(survey, "any"),
                                  [[0.0, 0.0], [1.0, 0.0]])
    sim_truth = ground_truth.find_truth(SMALL)
    with pytest.raises(Exception, match="unknown route 'nope'"):
        ground_truth.route_polyline(sim_truth, "nope")


def test_commands_run_the_graph_through_the_executor_given(tmp_path):
    """Another executor plugs in through Pipeline(executor=...): here one that hands every
    call on to the local one and records them."""
    from trailmap.pipeline import LocalExecutor

    class Recording:
        def __init__(self) -> None:
            self.local, self.calls = LocalExecutor(), []

        def prepare(self, ctx, stages, log_name=None):
            self.calls.append(("prepare", tuple(stages)))
            self.local.prepare(ctx, stages, log_name)

        def run(self, ctx, log, keys, stages, *, deskew=None):
            self.calls.append(("run", tuple(stages), tuple(keys)))
            return self.local.run(ctx, log, keys, stages, deskew=deskew)

    executor = Recording()
    with Pipeline(CFG, cache=tmp_path / "cache", executor=executor) as pipe:
        built = pipe.build_map(SMALL, None)
        pipe.terrain(SMALL, None, truth=False)
    assert executor.calls == [("prepare", BUILD), ("run", BUILD, BUILD),
                              ("prepare", ("terrain",)), ("run", ("terrain",), ("terrain",))]
    assert len(built.map) > 3000
    assert pipe.counters["terrain"].cached == 50  # the terrain run took the build's entry
