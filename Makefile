# Every target bootstraps what it needs: a .venv in the repo root and, when
# running as root on Debian, the headless GL libraries (EGL + OSMesa on Mesa).
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# torch first and pinned: an unpinned torch pulls a multi-GB CUDA build.
TORCH ?= torch==2.13.0
PYRENDER ?= pyrender==0.1.45
GL_DEBS := libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6

CATEGORY ?= mug
OUT ?= data
LIMIT ?=
WORKERS ?= $(shell nproc 2>/dev/null || echo 1)
BACKEND ?= auto
SEED ?=

render_args = $(if $(LIMIT),--limit $(LIMIT)) --workers $(WORKERS) --backend $(BACKEND) $(if $(SEED),--seed $(SEED)) $(if $(OVERWRITE),--overwrite)

# make demo / make reproduce: the paper's protocol through s3d-reproduce (resumable).
DEMO_OUT ?= runs/demo
DEMO_MODELS ?= 300
DEMO_STEPS ?= 1500
# one test and one val view a model: the fit is most of the evaluation's time
DEMO_VIEWS ?= 1
REPRO_OUT ?= runs/reproduce
CATEGORIES ?= mug chair airplane
CONFIG ?= cpu
STEPS ?=
DEVICE ?= auto

.PHONY: install test render meanshape inspect doctor bench-render bench-blender bench-levers bench-voxelize bench-train clean gl-libs demo reproduce

install: $(VENV)/.installed

# pyrender pins PyOpenGL==3.1.0, whose OSMesa binding is broken; its other
# needs are in pyproject.toml, so it goes in last, without its own pins.
$(VENV)/.installed: pyproject.toml | gl-libs
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH)"
	$(BIN)/python -m pip install -q -e ".[test,cluster]"
	$(BIN)/python -m pip install -q --no-deps "$(PYRENDER)"
	touch $@

gl-libs:
	@if ldconfig -p | grep -q libEGL_mesa && ldconfig -p | grep -q libOSMesa; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		echo "installing headless GL libraries: $(GL_DEBS)"; \
		(apt-get install -y -q $(GL_DEBS) >/dev/null 2>&1 || \
		 (apt-get update -q >/dev/null && apt-get install -y -q $(GL_DEBS) >/dev/null)) || \
		{ echo "could not install $(GL_DEBS); install them and retry" >&2; exit 1; }; \
	else \
		echo "warning: EGL/OSMesa libraries not found; install $(GL_DEBS) (as root) for offscreen rendering" >&2; \
	fi

test: install
	$(BIN)/python -m pytest -q tests

# The main job at small scale: 300 procedural mugs, their mean shape, the cpu
# config trained for 1500 steps (600 pose-first), the evaluation; prints the tables and where
# the pictures are (9 min 51 s to 14 min 35 s measured on fresh clones with their .venv
# built, 2 cores, as fast as the VM was; 14 min 00 s with the stretch head and the fit
# refined at 64 px, one view a model, on a slow night: docs/RESULTS.md).
demo: install
	$(BIN)/s3d-reproduce --out $(DEMO_OUT) --categories mug --methods selfsup --config cpu \
		--limit $(DEMO_MODELS) --steps $(DEMO_STEPS) --views $(DEMO_VIEWS) --workers $(WORKERS) \
		--device $(DEVICE)

# The full protocol per category: dataset of the spec's size (LIMIT=n for
# fewer), the self-supervised run, the 3D-supervised baseline, the mean-shape
# baseline, evaluation.  ABLATIONS=1 adds the paper's ablations, DIAGNOSTICS=1
# the true-pose rows; the same command again resumes where it stopped.
reproduce: install
	$(BIN)/s3d-reproduce --out $(REPRO_OUT) --categories "$(CATEGORIES)" --config $(CONFIG) \
		$(if $(LIMIT),--limit $(LIMIT)) $(if $(STEPS),--steps $(STEPS)) $(if $(ABLATIONS),--ablations) \
		$(if $(DIAGNOSTICS),--diagnostics) --workers $(WORKERS) --device $(DEVICE)

render: install
	$(BIN)/s3d-data render render_specs/$(CATEGORY).toml --out $(OUT) $(render_args)

meanshape: install
	$(BIN)/s3d-data meanshape $(OUT)/$(CATEGORY)

inspect: install
	$(BIN)/s3d-data inspect $(OUT)/$(CATEGORY)

doctor: install
	$(BIN)/s3d-data doctor

# Real meshes for the benchmark, where this checkout has them beside it.
REAL ?= $(wildcard ../shared/meshes/chair)
BENCH_MODELS ?= 30

bench-render: install
	$(BIN)/python bench/render.py --models $(BENCH_MODELS) $(if $(REAL),--real $(REAL)) --profile

# Against Blender's Cycles (skips when blender is not on PATH).
bench-blender: install
	$(BIN)/python bench/blender.py --models $(BENCH_MODELS)

bench-levers: install
	$(BIN)/python bench/levers.py --stages --runs $(if $(REAL),--real $(REAL))

bench-voxelize: install
	$(BIN)/python bench/voxelize.py --models 4 $(if $(REAL),--real $(REAL))

bench-train: install
	$(BIN)/python bench/train.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
