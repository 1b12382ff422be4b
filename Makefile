# trailmap: make demo (run the pipeline on the shipped sample) and make test (the test suite).
# Every target installs what it needs, so each works alone on a fresh machine.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TRAILMAP := $(BIN)/trailmap
SAMPLES := data/samples
SMALL := $(SAMPLES)/small/trail_small.mcap
SIM_SOURCES := $(wildcard src/trailmap/sim/*.py) src/trailmap/io/writer.py src/trailmap/robot.py \
	configs/worlds/trail_park.yaml configs/sim/default.yaml configs/robots/husky_hdl32e_zed2i.yaml
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: setup setup-yolo samples demo test lint bench sweep small-sample model clean-samples clean help

help:
	@echo "make demo     run trailmap on the shipped sample recording"
	@echo "make test     run the test suite (generates the standard samples first)"
	@echo "make setup-yolo  the Ultralytics environment of the yolo backend (~6 GB, cached)"
	@echo "make samples  generate the standard sample recordings into $(SAMPLES)/"
	@echo "make bench    run the benchmarks (prints figures, writes bench/results/*.json)"
	@echo "make sweep    the paper's Table I weight study on both routes (long)"
	@echo "make lint     ruff"
	@echo "make model    retrain the shipped segmentation model (long)"

# -- environment ------------------------------------------------------------------------------
setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@# open3d needs libusb-1.0 at import time
	@ldconfig -p | grep -q 'libusb-1.0.so.0' || { $(SUDO) apt-get update -qq && \
		$(SUDO) apt-get install -y -qq libusb-1.0-0 libgomp1; }
	@[ -x $(BIN)/python ] || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev,onnx]'
	@touch $@

# The yolo backend's own environment (ultralytics on torch 2.14.1 + torchvision 0.29.1), built
# once per envs/yolo/requirements.txt in ~/.cache/trailmap and linked as .venv-yolo; `make test`
# runs its end-to-end test whenever it exists.
setup-yolo:
	PYTHON=$(PYTHON) envs/yolo/setup.sh

# -- sample recordings (deterministic from fixed seeds; git-ignored, reused when up to date) ---
samples: $(SAMPLES)/.standard

$(SAMPLES)/.standard: $(VENV)/.installed $(SIM_SOURCES)
	$(TRAILMAP) simulate --route path1 --seed 1 --duration 25 --out $(SAMPLES)/trail_p1.mcap
	$(TRAILMAP) simulate --route path2 --seed 2 --duration 25 --out $(SAMPLES)/trail_p2.mcap
	$(TRAILMAP) simulate --route path1 --seed 3 --duration 4 \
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
		--sim-config configs/sim/small.yaml --out $(SMALL)

# The shipped segmentation model: trained by train-seg on datasets exported by the simulator
# (seeds distinct from the sample recordings'), evaluated on held-out simulated frames.
DATASETS := data/datasets
MODEL := $(SAMPLES)/models/trailnet.pt
model: $(VENV)/.installed $(SAMPLES)/.standard
	rm -rf $(DATASETS)/sim_train
	$(TRAILMAP) simulate --route path1 --seed 101 --dataset $(DATASETS)/sim_train
	$(TRAILMAP) simulate --route path2 --seed 102 --dataset $(DATASETS)/sim_train
	$(TRAILMAP) train-seg $(DATASETS)/sim_train --config configs/train/trailnet.yaml --out $(MODEL)
	$(TRAILMAP) eval-seg $(SAMPLES)/heldout --split all --model $(MODEL) \
		--json $(SAMPLES)/models/trailnet.heldout.json

# The paper's Table I study: survey drives of both routes (simulated once, as the paper
# teleoperated before planning), their maps (stage cache), 5 weights x 5 runs per route.
SWEEP := data/sweep
sweep: $(VENV)/.installed
	@[ -f $(SWEEP)/survey_path1.mcap ] || $(TRAILMAP) simulate --route path1 --seed 301 \
		--out $(SWEEP)/survey_path1.mcap
	@[ -f $(SWEEP)/survey_path2.mcap ] || $(TRAILMAP) simulate --route path2 --seed 302 \
		--out $(SWEEP)/survey_path2.mcap
	$(TRAILMAP) sweep-weights $(SWEEP)/survey_path1.mcap --route path1 --runs 5 --jobs 2 \
		--iterations 20000 --out out/sweep/path1
	$(TRAILMAP) sweep-weights $(SWEEP)/survey_path2.mcap --route path2 --runs 5 --jobs 2 \
		--iterations 20000 --out out/sweep/path2

clean-samples:
	rm -rf $(SAMPLES)/.standard $(SAMPLES)/trail_p1.* $(SAMPLES)/trail_p2.* $(SAMPLES)/formats

# -- the two commands of the README -----------------------------------------------------------
demo: $(VENV)/.installed
	$(TRAILMAP) info $(SMALL)
	$(TRAILMAP) eval-seg $(SMALL) --model $(MODEL) --every 2
	$(TRAILMAP) terrain $(SMALL) --out out/demo/terrain.mcap
	$(TRAILMAP) build-map $(SMALL) --model $(MODEL) --out out/demo/map
	$(TRAILMAP) plan --map out/demo/map --goal -35.0 -37.6 2.0 --out out/demo/plan
	@echo "demo outputs in out/demo/: terrain.mcap, map/ (map.mcap, map.ply, map.png),"
	@echo "plan/ (plan.mcap, plan.png); open the .mcap files in Foxglove"

test: $(VENV)/.installed $(SAMPLES)/.standard
	$(BIN)/pytest -q

lint: $(VENV)/.installed
	$(BIN)/ruff check src tests bench

bench: $(VENV)/.installed $(SAMPLES)/.standard
	$(BIN)/pip install -q -e '.[dev,bench]'
	$(BIN)/python bench/run.py

clean:
	rm -rf out bench/results .pytest_cache .ruff_cache
