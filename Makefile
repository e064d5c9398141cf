# Entry points; `make help` lists them. Every target sets up .venv first when needed.
PY      := .venv/bin/python
OUT     ?= out
DATA    ?=
SHARDS  ?= $(OUT)/shards
SYNTH_FRAMES ?= 32
WORKERS ?=
EXECUTOR ?= local
RAY_ADDRESS ?=
ALLOW_MISSING_RIGHT ?= 0
FILTER_BLEEDING ?= 0
# VERIFY=1: a rerun keeps a shard only when its content digest is as listed (reads every shard).
VERIFY ?= 0
# make stages SOURCE=kitti-object|kitti-raw|sceneflow|vkitti2 [SPLIT='list ...'] (docs/datasets.md).
# RUN_FLAGS is expanded here, before predict/eval's SPLIT default below.
SOURCE  ?=

RUN_FLAGS := $(if $(DATA),--data $(DATA),--synthetic-frames $(SYNTH_FRAMES)) \
             $(if $(SOURCE),--source $(SOURCE)) $(foreach s,$(SPLIT),--split $(s)) \
             $(if $(filter 1,$(ALLOW_MISSING_RIGHT)),--allow-missing-right) \
             $(if $(filter 1,$(FILTER_BLEEDING)),--filter-bleeding) \
             $(if $(WORKERS),--workers $(WORKERS)) --executor $(EXECUTOR) \
             $(if $(RAY_ADDRESS),--ray-address $(RAY_ADDRESS)) $(if $(filter 1,$(VERIFY)),--verify)

.PHONY: help setup stages verify stats report anchor-sweep inspect train train-paper predict eval eval-vkitti2 diagnose ablation test lint format bench bench-peers bench-loader bench-train gpu-check clean FORCE

help:
	@echo "make stages [DATA=kitti_root] [OUT=out]   build training shards (synthetic set without DATA)"
	@echo "    [SOURCE=kitti-object|kitti-raw|sceneflow|vkitti2] [SPLIT='list_or_name ...']"
	@echo "make verify [OUT=out]                    every shard's bytes against the manifest's digests"
	@echo "make stats [SHARDS=out/shards]           anchor coverage table, stats.json and plots"
	@echo "make report [OUT=out]                    the shard set as a static HTML site, OUT/report/index.html"
	@echo "make anchor-sweep [DATA=kitti_root]      candidate anchor designs against recall (synthetic set without DATA)"
	@echo "make inspect FRAME=000123                pictures of one frame from its shard row"
	@echo "make train [SHARDS=...] [PRESET=tiny|full] [SCHEDULE=cpu] [ARGS='key=value ...']"
	@echo "                                          train in stages: disparity, detector warm-up, then jointly"
	@echo "make train-paper [SCENEFLOW=...] [RAW=... SPLIT=eigen_train_list] [OBJECT=...] [PRESET=tiny|full] [ARGS=...]"
	@echo "                                          the paper's three stages: Scene Flow, KITTI raw, KITTI object"
	@echo "                                          (synthetic layouts without data; shards built first)"
	@echo "make eval [CKPT=...] [SHARDS=...] [EVAL_ARGS=...]  predict the val split, score it, write report.md"
	@echo "make eval-vkitti2 [VKITTI2=...] [CKPT=...] the Virtual KITTI 2 depth table (synthetic layout without data)"
	@echo "make diagnose [CKPT=...] [SHARDS=...] [DIAGNOSE_FRAMES=N]  proposal recall, header and disparity oracles, AP"
	@echo "make ablation [ABLATION_BUDGET=1]        the paper's ablation from one disparity checkpoint, with seeds"
	@echo "make test                                 lint, format check and the test suite"
	@echo "make test-browser                         the reports checked in headless Chromium"
	@echo "make bench                                speed, scaling, memory, scale projection, peers,"
	@echo "                                          the shard checks on read against a training step"
	@echo "make bench-peers                          ours beside disparity-only scripts, same frames"
	@echo "make bench-loader                         training loader samples/s, proposal work"
	@echo "make bench-train                          training samples/s of both presets"
	@echo "make gpu-check                            on a GPU: the suite, bf16 steps, speed, memory (gpu_check.json)"

setup: .venv/.installed

.venv/.installed: requirements.txt scripts/setup.sh
	bash scripts/setup.sh

stages: setup
	$(PY) -m pipeline run --out $(OUT) $(RUN_FLAGS)

# Every shard's content digest against the manifest's (a rerun with VERIFY=1 rebuilds the bad ones).
verify: setup
	$(PY) -m pipeline verify $(OUT)

stats: setup
	$(PY) -m pipeline stats --shards $(SHARDS) --out $(OUT)/stats

# The shard set's site; an evaluation of these shards (EVAL_OUT) adds its figures to frame pages.
report: setup
	$(PY) -m pipeline report $(OUT) $(if $(wildcard $(EVAL_OUT)/metrics.json),--eval $(EVAL_OUT)) \
	    $(if $(WORKERS),--workers $(WORKERS))

# Label stages only (no LiDAR); without DATA on the synthetic set `make stages` generates.
anchor-sweep: setup
	$(PY) -m pipeline anchors sweep --out $(OUT)/anchor_sweep \
	    $(if $(DATA),--data $(DATA),--synthetic-dir $(OUT)/synthetic_kitti --synthetic-frames $(SYNTH_FRAMES))

PRESET    ?= tiny
TRAIN_OUT ?= $(OUT)/train
CONFIG    ?=
SCHEDULE  ?= cpu
# The CPU recipe's synthetic set (docs/training.md): more frames than
# `make stages` makes, rendered at half KITTI's resolution with a 96 px disparity range.
RECIPE_OUT    ?= $(OUT)/recipe
RECIPE_FRAMES ?= 320
RECIPE_SCALE  ?= 0.5
RECIPE_MAX_DISPARITY ?= 96
RECIPE_SEED   ?= 0
# With SHARDS given, train and evaluate on them; otherwise on the recipe's set (built if needed).
MODEL_SHARDS := $(if $(filter command line environment,$(origin SHARDS)),$(SHARDS),$(RECIPE_OUT)/shards)
# The recipe's shards, built first when a target reads them.
RECIPE_SHARDS_PREREQ := $(if $(filter $(RECIPE_OUT)/shards,$(MODEL_SHARDS)),$(RECIPE_OUT)/shards/_SUCCESS)
train: setup $(RECIPE_SHARDS_PREREQ)
	$(PY) -m model schedule --schedule $(SCHEDULE) --shards $(MODEL_SHARDS) --out $(TRAIN_OUT) \
	    --preset $(PRESET) $(if $(CONFIG),--config $(CONFIG)) $(ARGS)

$(RECIPE_OUT)/shards/_SUCCESS:
	$(PY) -m pipeline run --out $(RECIPE_OUT) --synthetic-frames $(RECIPE_FRAMES) \
	    --synthetic-scale $(RECIPE_SCALE) --max-disparity $(RECIPE_MAX_DISPARITY) \
	    --seed $(RECIPE_SEED) $(if $(WORKERS),--workers $(WORKERS))

$(OUT)/shards/_SUCCESS:
	$(MAKE) stages SPLIT=

# make train-paper: the paper's schedule (model/training/schedule.py "paper"; docs/datasets.md,
# "The three-stage schedule"), each stage on its own shards, built first into PAPER_OUT/<source>/ from SCENEFLOW,
# RAW (with the Eigen training list(s) SPLIT, FILE or NAME=FILE; a FILE is the train split, so
# the overlap filter applies) and OBJECT, or from each source's synthetic layout without them.
# The shard builds always run: `pipeline run` keeps shards whose inputs and settings are current.
PAPER_OUT       ?= $(OUT)/paper
PAPER_TRAIN_OUT ?= $(PAPER_OUT)/train
SCENEFLOW ?=
RAW       ?=
OBJECT    ?=
PAPER_FRAMES ?= 8
PAPER_MAX_DISPARITY ?=
PAPER_RUN_ARGS ?=
PAPER_SPLIT := $(if $(filter command line environment,$(origin SPLIT)),$(SPLIT))
PAPER_FLAGS := --synthetic-frames $(PAPER_FRAMES) $(if $(WORKERS),--workers $(WORKERS)) \
               $(if $(PAPER_MAX_DISPARITY),--max-disparity $(PAPER_MAX_DISPARITY)) $(PAPER_RUN_ARGS)
train-paper: setup $(PAPER_OUT)/sceneflow/shards/_SUCCESS $(PAPER_OUT)/kitti-raw/shards/_SUCCESS \
             $(PAPER_OUT)/kitti-object/shards/_SUCCESS
	$(PY) -m model schedule --schedule paper --preset $(PRESET) --out $(PAPER_TRAIN_OUT) \
	    --shards sceneflow=$(PAPER_OUT)/sceneflow/shards --shards raw=$(PAPER_OUT)/kitti-raw/shards \
	    --shards object=$(PAPER_OUT)/kitti-object/shards $(if $(CONFIG),--config $(CONFIG)) $(ARGS)

$(PAPER_OUT)/sceneflow/shards/_SUCCESS: FORCE
	$(PY) -m pipeline run --source sceneflow --out $(PAPER_OUT)/sceneflow \
	    $(if $(SCENEFLOW),--data $(SCENEFLOW)) $(PAPER_FLAGS)

$(PAPER_OUT)/kitti-raw/shards/_SUCCESS: FORCE
	$(PY) -m pipeline run --source kitti-raw --out $(PAPER_OUT)/kitti-raw $(if $(RAW),--data $(RAW)) \
	    $(foreach s,$(PAPER_SPLIT),--split $(if $(findstring =,$(s)),$(s),train=$(s))) $(PAPER_FLAGS)

$(PAPER_OUT)/kitti-object/shards/_SUCCESS: FORCE
	$(PY) -m pipeline run --source kitti-object --out $(PAPER_OUT)/kitti-object \
	    $(if $(OBJECT),--data $(OBJECT)) $(PAPER_FLAGS)

FORCE:

CKPT     ?= $(TRAIN_OUT)/checkpoint.pt
SPLIT    ?= val
PRED_OUT ?= $(OUT)/predict
EVAL_OUT ?= $(OUT)/eval
# EVAL_ARGS='network.key=value ...': prediction settings over the checkpoint's own (make eval,
# make diagnose), e.g. a post-processing step the checkpoint was trained before.
EVAL_ARGS ?=
predict: setup $(RECIPE_SHARDS_PREREQ)
	$(PY) -m model predict --ckpt $(CKPT) --shards $(MODEL_SHARDS) --split $(SPLIT) --out $(PRED_OUT)

# Without CKPT, evaluate the model `make train` trains (training it first if needed).
eval: setup $(RECIPE_SHARDS_PREREQ) $(if $(filter $(TRAIN_OUT)/checkpoint.pt,$(CKPT)),$(TRAIN_OUT)/checkpoint.pt)
	$(PY) -m model eval --ckpt $(CKPT) --shards $(MODEL_SHARDS) --split $(SPLIT) --out $(EVAL_OUT) \
	    --diagnose $(DIAGNOSE_OUT)/diagnose.json $(EVAL_ARGS)

# make eval-vkitti2: the paper's Virtual KITTI 2 evaluation (no fine-tuning) of CKPT, default the
# train-paper model, on VKITTI2's VKITTI2_SPLIT variation (the synthetic layout without VKITTI2),
# shards built into PAPER_OUT/vkitti2/ first; the report adds the Virtual KITTI 2 depth table.
VKITTI2       ?=
VKITTI2_SPLIT ?= 15-deg-left
VKITTI2_CKPT := $(if $(filter command line environment,$(origin CKPT)),$(CKPT),$(PAPER_TRAIN_OUT)/checkpoint.pt)
eval-vkitti2: setup $(PAPER_OUT)/vkitti2/shards/_SUCCESS \
              $(if $(filter $(PAPER_TRAIN_OUT)/checkpoint.pt,$(VKITTI2_CKPT)),$(PAPER_TRAIN_OUT)/checkpoint.pt)
	$(PY) -m model eval --ckpt $(VKITTI2_CKPT) --shards $(PAPER_OUT)/vkitti2/shards \
	    --split $(VKITTI2_SPLIT) --out $(OUT)/eval_vkitti2

$(PAPER_OUT)/vkitti2/shards/_SUCCESS: FORCE
	$(PY) -m pipeline run --source vkitti2 --out $(PAPER_OUT)/vkitti2 $(if $(VKITTI2),--data $(VKITTI2)) \
	    --split $(VKITTI2_SPLIT) $(PAPER_FLAGS)

$(PAPER_TRAIN_OUT)/checkpoint.pt:
	$(MAKE) train-paper

DIAGNOSE_OUT ?= $(OUT)/diagnose
# DIAGNOSE_FRAMES=N diagnoses the split's first N frames only (the whole split by default).
DIAGNOSE_FRAMES ?=
diagnose: setup $(RECIPE_SHARDS_PREREQ) $(if $(filter $(TRAIN_OUT)/checkpoint.pt,$(CKPT)),$(TRAIN_OUT)/checkpoint.pt)
	$(PY) -m model diagnose --ckpt $(CKPT) --shards $(MODEL_SHARDS) --split $(SPLIT) \
	    --json $(DIAGNOSE_OUT)/diagnose.json $(if $(DIAGNOSE_FRAMES),--frames $(DIAGNOSE_FRAMES)) \
	    --page $(EVAL_OUT) $(EVAL_ARGS)

$(TRAIN_OUT)/checkpoint.pt:
	$(MAKE) train

ABLATION_OUT ?= $(OUT)/ablation
ABLATION_BUDGET ?=
# The shared disparity stage: `make train`'s stage 1 where it ran (the same shards), else trained.
ABLATION_SHARED ?= $(wildcard $(TRAIN_OUT)/1-disparity/checkpoint.pt)
ablation: setup $(RECIPE_SHARDS_PREREQ)
	$(PY) -m model ablation --shards $(MODEL_SHARDS) --out $(ABLATION_OUT) --preset $(PRESET) \
	    $(if $(ABLATION_BUDGET),--budget $(ABLATION_BUDGET)) $(if $(ABLATION_SHARED),--shared $(ABLATION_SHARED))

FRAME ?= 000000
inspect: setup
	$(PY) -m pipeline inspect --shards $(SHARDS) --frame $(FRAME) --out $(OUT)/inspect

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: setup
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

test: lint
	$(PY) -m pytest

test-browser: setup
	$(PY) -m pytest -q tests/test_report.py

bench: setup
	$(PY) scripts/bench.py --json bench.json
	$(PY) scripts/bench_peers.py --json bench_peers.json
	$(PY) scripts/bench_labels.py
	$(PY) scripts/bench_report.py --json bench_report.json
	$(PY) scripts/bench_shard_check.py --json bench_shard_check.json

bench-peers: setup
	$(PY) scripts/bench_peers.py --json bench_peers.json

bench-loader: setup
	$(PY) scripts/bench_loader.py --json bench_loader.json

# scripts/gpu_check.sh: what the first GPU run should measure (docs/benchmarks.md); --dry-run in CI.
gpu-check: setup
	PY=$(PY) bash scripts/gpu_check.sh --out gpu_check.json

bench-train: setup
	$(PY) scripts/bench_train.py --json bench_train.json

clean:
	rm -rf $(OUT) .pytest_cache .ruff_cache
