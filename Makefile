# trailmap: make demo (run the pipeline on the shipped sample) and make test (the test suite).
# Every target installs what it needs, so each works alone on a fresh machine.

PYTHON ?= python3
# exact versions of every package (constraints.txt: the CPU torch build the figures and pinned
# digests were taken with); PIP_EXTRA adds pip options, e.g. an index serving that torch build
CONSTRAINTS := constraints.txt
PIP_EXTRA ?=
PIP_INSTALL = $(BIN)/pip install -q -c $(CONSTRAINTS) $(PIP_EXTRA)
VENV := .venv
BIN := $(VENV)/bin
TRAILMAP := $(BIN)/trailmap
SAMPLES := data/samples
SMALL := $(SAMPLES)/small/trail_small.mcap
SIM_SOURCES := $(wildcard src/trailmap/sim/*.py) src/trailmap/io/writer.py src/trailmap/robot.py \
	configs/worlds/trail_park.yaml configs/sim/default.yaml configs/robots/husky_hdl32e_zed2i.yaml
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: setup setup-yolo samples demo test lint docs bench bench-long sweep small-sample model model-standard clean-samples clean help

help:
	@echo "make demo     run trailmap on the shipped sample recording"
	@echo "make test     run the test suite (generates the standard samples first)"
	@echo "make setup-yolo  the Ultralytics environment of the yolo backend (~6 GB, cached)"
	@echo "make samples  generate the standard sample recordings into $(SAMPLES)/"
	@echo "make bench    run the benchmarks (prints figures, writes bench/results/*.json)"
	@echo "make bench-long  only build-map's bench, 60 s and 10-minute drives (MINUTES=60: an hour)"
	@echo "make sweep    the paper's Table I weight study on both routes (long)"
	@echo "make lint     ruff"
	@echo "make docs     regenerate docs/cli.md (the CLI reference) from the CLI"
	@echo "make model    train the shipped model's recipe (many worlds), evaluate on held-out worlds (long)"
	@echo "make model-standard  train the previous recipe (the standard park only; long)"

# -- environment ------------------------------------------------------------------------------
setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml $(CONSTRAINTS)
	@# open3d needs libusb-1.0 at import time
	@ldconfig -p | grep -q 'libusb-1.0.so.0' || { $(SUDO) apt-get update -qq && \
		$(SUDO) apt-get install -y -qq libusb-1.0-0 libgomp1; }
	@[ -x $(BIN)/python ] || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(PIP_INSTALL) -e '.[dev,onnx,ray]'
	@touch $@

# The yolo backend's own environment (ultralytics on torch 2.14.1 + torchvision 0.29.1), built
# once per envs/yolo/requirements.txt in ~/.cache/trailmap and linked as .venv-yolo; `make test`
# runs its end-to-end test whenever it exists.
setup-yolo:
	PYTHON=$(PYTHON) envs/yolo/setup.sh

# -- sample recordings (deterministic from fixed seeds; git-ignored, reused when up to date) ---
samples: $(SAMPLES)/.standard

$(SAMPLES)/.standard: $(VENV)/.installed $(SIM_SOURCES)
	$(TRAILMAP) simulate --route path1 --seed 1 --duration 25 --overwrite \
		--out $(SAMPLES)/trail_p1.mcap
	$(TRAILMAP) simulate --route path2 --seed 2 --duration 25 --overwrite \
		--out $(SAMPLES)/trail_p2.mcap
	$(TRAILMAP) simulate --route path1 --seed 3 --duration 4 --overwrite \
		--out $(SAMPLES)/formats/trail_p1_short.mcap \
		--out $(SAMPLES)/formats/trail_p1_short.bag \
		--out $(SAMPLES)/formats/trail_p1_short
	rm -rf $(SAMPLES)/heldout
	$(TRAILMAP) simulate --route path1 --seed 201 --duration 60 --dataset $(SAMPLES)/heldout
	$(TRAILMAP) simulate --route path2 --seed 202 --duration 60 --dataset $(SAMPLES)/heldout
	@touch $@

# The small committed recording (regenerate rarely: each regeneration grows the history).
small-sample: $(VENV)/.installed
	$(TRAILMAP) simulate --route path1 --seed 11 --duration 5 \
		--sim-config small --out $(SMALL) --overwrite

# The shipped segmentation model: trained by train-seg on datasets exported by the simulator
# (seeds distinct from the sample recordings'), evaluated on held-out simulated frames.
DATASETS := data/datasets
MODEL := $(SAMPLES)/models/trailnet.pt
# Training and held-out worlds: the standard park and parks generated from world seeds
# (trailmap simulate --world-seed); held-out seeds never appear in training. Whole routes,
# every 40th camera frame (configs/sim/dataset_sim.yaml), sensor seed = world seed + route;
# the training sets add frames with a structure or a rock close (dataset_sim_train.yaml).
TRAIN_WORLDS := 1001 1002 1003 1004 1005 1006 1007 1008 1009 1010 1011 1012
HELDOUT_WORLDS := 2001 2002 2003 2004
# a second held-out set, first judged after the weights were chosen (the card gives both)
HELDOUT_WORLDS_B := 4001 4002 4003 4004
DATASET_SIM := configs/sim/dataset_sim.yaml
DATASET_SIM_TRAIN := configs/sim/dataset_sim_train.yaml
# the recipe of the shipped weights; its output replaces $(MODEL) only by hand, once its
# figures are checked (see the model card)
WORLDS_MODEL := out/models/trailnet_worlds.pt
model: $(VENV)/.installed $(SAMPLES)/.standard
	rm -rf $(DATASETS)/sim_train $(DATASETS)/heldout_worlds $(DATASETS)/heldout_worlds_b
	$(TRAILMAP) simulate --route path1 --seed 101 --sim-config $(DATASET_SIM_TRAIN) \
		--dataset $(DATASETS)/sim_train
	$(TRAILMAP) simulate --route path2 --seed 102 --sim-config $(DATASET_SIM_TRAIN) \
		--dataset $(DATASETS)/sim_train
	set -e; for w in $(TRAIN_WORLDS); do for r in 1 2; do \
		$(TRAILMAP) simulate --world-seed $$w --route path$$r --seed $$w$$r \
			--sim-config $(DATASET_SIM_TRAIN) --dataset $(DATASETS)/sim_train; done; done
	set -e; for w in $(HELDOUT_WORLDS); do for r in 1 2; do \
		$(TRAILMAP) simulate --world-seed $$w --route path$$r --seed $$w$$r \
			--sim-config $(DATASET_SIM) --dataset $(DATASETS)/heldout_worlds; done; done
	set -e; for w in $(HELDOUT_WORLDS_B); do for r in 1 2; do \
		$(TRAILMAP) simulate --world-seed $$w --route path$$r --seed $$w$$r \
			--sim-config $(DATASET_SIM) --dataset $(DATASETS)/heldout_worlds_b; done; done
	$(TRAILMAP) train-seg $(DATASETS)/sim_train --config configs/train/trailnet.yaml \
		--out $(WORLDS_MODEL) --overwrite
	$(TRAILMAP) eval-seg $(DATASETS)/heldout_worlds --split all --model $(WORLDS_MODEL) \
		--json out/models/trailnet_worlds.heldout_worlds.json --overwrite
	$(TRAILMAP) eval-seg $(DATASETS)/heldout_worlds_b --split all --model $(WORLDS_MODEL) \
		--json out/models/trailnet_worlds.heldout_worlds_b.json --overwrite
	$(TRAILMAP) eval-seg $(SAMPLES)/heldout --split all --model $(WORLDS_MODEL) \
		--json out/models/trailnet_worlds.heldout.json --overwrite

# The recipe of the previous weights: the standard park only (seeds 101/102, every 5th frame).
STANDARD_MODEL := out/models/trailnet_standard.pt
model-standard: $(VENV)/.installed $(SAMPLES)/.standard
	rm -rf $(DATASETS)/sim_standard
	$(TRAILMAP) simulate --route path1 --seed 101 --dataset $(DATASETS)/sim_standard
	$(TRAILMAP) simulate --route path2 --seed 102 --dataset $(DATASETS)/sim_standard
	$(TRAILMAP) train-seg $(DATASETS)/sim_standard --config configs/train/trailnet_standard.yaml \
		--out $(STANDARD_MODEL) --overwrite
	$(TRAILMAP) eval-seg $(SAMPLES)/heldout --split all --model $(STANDARD_MODEL) \
		--json out/models/trailnet_standard.heldout.json --overwrite

# The paper's Table I study: survey drives of both routes (simulated once, as the paper
# teleoperated before planning), their maps (stage cache), 5 weights x 5 runs per route.
SWEEP := data/sweep
sweep: $(VENV)/.installed
	@[ -f $(SWEEP)/survey_path1.mcap ] || $(TRAILMAP) simulate --route path1 --seed 301 \
		--out $(SWEEP)/survey_path1.mcap
	@[ -f $(SWEEP)/survey_path2.mcap ] || $(TRAILMAP) simulate --route path2 --seed 302 \
		--out $(SWEEP)/survey_path2.mcap
	$(TRAILMAP) sweep-weights $(SWEEP)/survey_path1.mcap --route path1 --runs 5 --jobs 2 \
		--iterations 20000 --out out/sweep/path1 --overwrite
	$(TRAILMAP) sweep-weights $(SWEEP)/survey_path2.mcap --route path2 --runs 5 --jobs 2 \
		--iterations 20000 --out out/sweep/path2 --overwrite

clean-samples:
	rm -rf $(SAMPLES)/.standard $(SAMPLES)/trail_p1.* $(SAMPLES)/trail_p2.* $(SAMPLES)/formats

# -- the two commands of the README -----------------------------------------------------------
demo: $(VENV)/.installed
	$(TRAILMAP) info $(SMALL)
	$(TRAILMAP) eval-seg $(SMALL) --every 2
	$(TRAILMAP) terrain $(SMALL) --out out/demo/terrain.mcap --overwrite
	$(TRAILMAP) build-map $(SMALL) --config sparse_lidar --out out/demo/map --overwrite
	$(TRAILMAP) plan --map out/demo/map --goal -35.0 -37.6 2.0 --out out/demo/plan --overwrite
	@echo "demo outputs in out/demo/: terrain.mcap, map/ (map.mcap, map.ply, map.png),"
	@echo "plan/ (plan.mcap, plan.png); open the .mcap files in Foxglove"

# The suite includes tests/test_wheel_install.py: the built wheel installed into a fresh venv
# (as pip, pipx or uv install it) runs every command from a folder outside the checkout.
test: $(VENV)/.installed $(SAMPLES)/.standard
	$(BIN)/pytest -q

lint: $(VENV)/.installed
	$(BIN)/ruff check src tests bench

docs: $(VENV)/.installed
	$(TRAILMAP) cli-reference > docs/cli.md

bench: $(VENV)/.installed $(SAMPLES)/.standard
	$(PIP_INSTALL) -e '.[dev,onnx,ray,bench]'
	$(BIN)/python bench/run.py

# build-map's bench alone: the 60 s recording and a MINUTES-minute drive (default 10; time per
# frame in its first and last minute, peak RSS, cache size); make bench runs it too.
# `make bench-long MINUTES=60`: the hour-long drive (about 96 GB of recording on disk; with
# COMPRESSED=1 its images compressed and its LiDAR as packets, about 19 GB)
MINUTES ?= 10
bench-long: $(VENV)/.installed
	$(PIP_INSTALL) -e '.[dev,onnx,ray,bench]'
	$(BIN)/python bench/bench_pipeline.py --minutes $(MINUTES) $(if $(COMPRESSED),--compressed-long)

clean:
	rm -rf out bench/results .pytest_cache .ruff_cache
