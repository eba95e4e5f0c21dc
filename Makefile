# svdag: `make serve` runs the service, `make check` runs every check (lint, types, tests).
# Each target sets up .venv first.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup openvdb serve check test test-slow test-all test-docker lint typecheck format bench bench-trace \
	bench-highres bench-service bench-scale bench-load bench-reader bench-viewer bench-export \
	bench-colors clean

setup: $(STAMP) openvdb

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV) || { \
	  echo "venv failed: installing Debian's python3-venv"; rm -rf $(VENV); \
	  apt-get update -qq && apt-get install -y -qq python3-venv && $(PYTHON) -m venv $(VENV); }
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	@touch $(STAMP)

# OpenVDB's Python module for the VDB export and .vdb uploads: Debian's python3-openvdb,
# built for Debian's /usr/bin/python3 (svdag runs it there in a helper process); installed
# with apt-get when missing, as python3-venv is above (it needs root; without it, say so).
openvdb:
	@/usr/bin/python3 -c "import pyopenvdb" 2>/dev/null || { \
	  echo "installing Debian's python3-openvdb"; apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-openvdb; } || \
	  echo "make: python3-openvdb is not installed (apt-get failed): VDB export and .vdb uploads are off" >&2

serve: $(STAMP)
	$(BIN)/svdag serve

check: lint typecheck test

# pytest exits 5 when it selected no test at all: that fails too, and says so.
define pytest
	$(BIN)/python -m pytest -q $(1) || { status=$$?; \
	  if [ $$status -eq 5 ]; then echo "make: pytest $(or $(1),-m 'not slow') selected no tests" >&2; fi; \
	  exit $$status; }
endef

# The default suite: everything but the cases marked slow, in PYTEST_WORKERS processes
# (pytest-xdist; each test file in one process, its fixtures shared there; 0: one process).
# Much of the suite waits on the services it starts: two processes keep both cores busy.
PYTEST_WORKERS ?= 2
test: $(STAMP)
	$(call pytest,-n $(PYTEST_WORKERS) --dist loadfile)

# The slow cases alone (depth-13 builds of every shared mesh).
test-slow: $(STAMP)
	$(call pytest,-m slow)

test-all: $(STAMP)
	$(call pytest,-m '')

# docker/ built and run (tests/docker): installs Debian's docker.io, docker-compose and
# debootstrap when missing and starts dockerd when none runs; needs root.
test-docker: $(STAMP)
	$(call pytest,-m docker tests/docker)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports

typecheck: $(STAMP)
	$(BIN)/mypy

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: $(STAMP)
	$(BIN)/python bench/bench_build.py

# MAX_DEPTH=13 make bench-highres stops the sweep earlier; MESHES="a.obj b.obj" picks meshes.
MAX_DEPTH ?= 17
bench-highres: $(STAMP)
	$(BIN)/python bench/bench_highres.py --max-depth $(MAX_DEPTH) $(if $(MESHES),--meshes $(MESHES))

# SSVDAG against the plain DAG, depths 10..SYM_MAX_DEPTH (17 possible); MESHES= picks meshes.
SYM_MAX_DEPTH ?= 15
.PHONY: bench-symmetry
bench-symmetry: $(STAMP)
	$(BIN)/python bench/bench_symmetry.py --max-depth $(SYM_MAX_DEPTH) $(if $(MESHES),--meshes $(MESHES))

bench-service: $(STAMP)
	$(BIN)/python bench/bench_service.py

bench-trace: $(STAMP)
	$(BIN)/python bench/bench_trace.py

# The colour stream's codec: bits/voxel, speed and PSNR at E = 0, 4, 8 (scenes at depths 8-10).
.PHONY: bench-colors-codec
bench-colors-codec: $(STAMP)
	$(BIN)/python bench/bench_colors_codec.py

# Issue 14's colour benchmark: build time with colours against without, bits/voxel at
# E = 0, 4, 8 beside RGB8 and a palette, PSNR, rays/s with colours against without, on the
# colour scenes at COLOR_DEPTHS (COLOR_SCENES= picks scenes; COLOR_BUDGET= bounds the seconds).
COLOR_DEPTHS ?= 8 9 10 11 12 13
COLOR_BUDGET ?= 3600
bench-colors: $(STAMP)
	$(BIN)/python bench/bench_colors.py --depths $(COLOR_DEPTHS) --budget $(COLOR_BUDGET) \
	  $(if $(COLOR_SCENES),--scenes $(COLOR_SCENES))

bench-scale: $(STAMP)
	$(BIN)/python bench/bench_scale.py

# The browser viewer in headless Chromium: time to first frame and full detail, fps at 1280x720.
bench-viewer: $(STAMP)
	$(BIN)/python bench/bench_viewer.py --screenshots docs/screenshots

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .mypy_cache .ruff_cache .import_linter_cache

# 64 clients for 60 s mixing uploads, reads, rays and renders (CLIENTS=, LOAD_SECONDS= change it).
CLIENTS ?= 64
LOAD_SECONDS ?= 60
bench-load: $(STAMP)
	$(BIN)/python bench/bench_load.py --clients $(CLIENTS) --seconds $(LOAD_SECONDS)

# Export time and size of the bunny at depths 10, 13 and 15 per format, beside OpenVDB's
# own level-set conversion (needs Debian's python3-openvdb: `make openvdb`).
bench-export: $(STAMP) openvdb
	$(BIN)/python bench/bench_export.py

# DAG.load's time and memory per depth (READER_FILES=...; READER_OLD=a checkout of the old
# reader), 1M contains, 1M camera rays on RAY_FILE, open_remote's bytes at REMOTE_DEPTH.
READER_FILES ?=
READER_OLD ?=
RAY_FILE ?=
REMOTE_DEPTH ?= 15
bench-reader: $(STAMP)
	$(BIN)/python bench/bench_reader.py $(if $(READER_FILES),--files $(READER_FILES)) \
	  $(if $(READER_OLD),--old $(READER_OLD)) $(if $(RAY_FILE),--ray-file $(RAY_FILE)) \
	  --remote-depth $(REMOTE_DEPTH)

# One build's time by step and thread (bench/profile_build.py); PROFILE_DEPTH, PROFILE_MESH.
PROFILE_DEPTH ?= 15
PROFILE_MESH ?= stanford_bunny.obj
.PHONY: profile-build
profile-build: $(STAMP)
	$(BIN)/python bench/profile_build.py --mesh $(PROFILE_MESH) --depth $(PROFILE_DEPTH)
