# sagtwin_ros: build, test and run without a ROS install (ROS 2 Jazzy from PyPI wheels).
#
#   make run     the main job (.venv/bin/sagtwin run $(RUN_ARGS)); ROS_DOMAIN_ID defaults to 42
#   make test    ruff check, ruff format --check, pytest (installs Debian's chromium when root)
#   make bench   every benchmarks/bench_*.py
#   make mills   the three simulated mills end to end (onboard ... replay, soak)
#   make chaos   the long chaos run: every node SIGKILLed during days of tracking (runs/chaos)
#   make soak-graph  30 plant days through the graph and through replay (SOAK_DAYS=30)
#   make scenarios   every scenario 5 times (delays, retrains) and river's detectors beside ours
#   make supervise   the y^LIM supervisor against fixed y^LIM, 30 simulated days x 4 seeds (runs/supervise)
#   make fleet-scale fleets of 10 .. 200 simulated mills at real time: latency, memory, CPU per mill
#   make two-hosts-traffic  DDS traffic of one mill between an edge and a compute network namespace
#   make lint | format | clean
#
# Set-up is done once and then skipped. Every step leaves a stamp file inside .venv, so deleting
# .venv (make clean) resets everything:
#   .venv/.stamp-venv     python3 -m venv + pip upgrade
#   .venv/.stamp-reqs     pip install -r requirements.txt   (key: sha256 of requirements.txt)
#   .venv/.stamp-project  pip install -e .                  (key: sha256 of setup.py, setup.cfg)
#   .venv/.stamp-patch    wheel path fixes in .venv/share/*/cmake/*.cmake (after every pip install)
#   .venv/.stamp-msgs     cmake build + install of msg_defs/sagtwin_msgs   (key: sha256 of msg_defs/**
#                         and of requirements.txt)
# A stamp is a make target with its inputs as prerequisites (cheap mtime check). When an input is
# newer, the recipe compares the stored content key first: same content -> only touch the stamp
# (e.g. after a git checkout that changed mtimes); different content -> redo the step.

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := help
.DELETE_ON_ERROR:

PYTHON ?= python3
VENV := $(CURDIR)/.venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
RUFF := $(VENV)/bin/ruff
BUILD_DIR := $(CURDIR)/build

RUN_ARGS ?=
ROS_DOMAIN_ID ?= 42

# Environment of every recipe (and so of every Python process started here). AMENT_PREFIX_PATH
# is not set by the wheels; interface lookup needs it. Discovery stays on this host.
export AMENT_PREFIX_PATH := $(VENV)
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID

STAMP_VENV := $(VENV)/.stamp-venv
STAMP_REQS := $(VENV)/.stamp-reqs
STAMP_PROJECT := $(VENV)/.stamp-project
STAMP_PATCH := $(VENV)/.stamp-patch
STAMP_MSGS := $(VENV)/.stamp-msgs

MSG_PKG := sagtwin_msgs
MSG_FILES := $(shell find msg_defs -type f 2>/dev/null)

# Usage inside a recipe: $(call stamp_is_current,STAMPFILE,KEY-VARIABLE-NAME) -> shell test.
stamp_is_current = [ -f $(1) ] && [ "$$(cat $(1))" = "$$$(2)" ]

# cmake and g++ are needed to build the interface package. Installed with apt when root.
ensure_toolchain = missing=""; \
	for t in cmake g++; do command -v $$t >/dev/null 2>&1 || missing="$$missing $$t"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "make: installing$$missing with apt-get"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq cmake g++; \
	  else \
	    echo "make: error: missing$$missing (needed to build msg_defs); install them, e.g. 'sudo apt-get install cmake g++'" >&2; \
	    exit 1; \
	  fi; \
	fi

# Debian's Chromium runs the HTML report's browser test (tests/test_html_report.py). Installed with
# apt when root and missing; otherwise that test is skipped, saying so.
CHROMIUM ?= /usr/bin/chromium
.PHONY: browser
browser:
	@if [ ! -x "$(CHROMIUM)" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "make: installing chromium with apt-get (the HTML report's browser test)"; \
	    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } \
	      || echo "make: warning: could not install chromium; the browser test will be skipped" >&2; \
	  else \
	    echo "make: note: no $(CHROMIUM) (e.g. 'sudo apt-get install chromium'); the browser test will be skipped"; \
	  fi; \
	fi

.PHONY: help venv interfaces run test bench lint format clean

help:
	@echo "targets: run test bench lint format clean (internal: venv interfaces)"
	@echo "variables: RUN_ARGS='...' ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) PYTHON=$(PYTHON)"

# ---------------------------------------------------------------- set-up (internal)

venv: $(STAMP_PROJECT) $(STAMP_PATCH)

interfaces: $(STAMP_MSGS)

$(STAMP_VENV):
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' || { \
	  echo "make: error: $(PYTHON) must be Python 3.11 (the ROS 2 Jazzy wheels are cp311); set PYTHON=..." >&2; exit 1; }
	@$(ensure_toolchain)
	@# An existing working .venv (e.g. made by hand) is adopted, not re-created.
	[ -x $(PY) ] && $(PY) -c '' 2>/dev/null || $(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip
	@touch $@

$(STAMP_REQS): requirements.txt $(STAMP_VENV)
	@key=$$(sha256sum requirements.txt | cut -d' ' -f1); \
	if $(call stamp_is_current,$@,key); then touch $@; exit 0; fi; \
	echo "$(PIP) install -r requirements.txt"; \
	$(PIP) install -r requirements.txt; \
	echo "$$key" > $@

# --no-build-isolation: build the editable wheel with the pinned setuptools already in the venv
# instead of downloading one into a temporary build env (faster, works from a local index).
$(STAMP_PROJECT): setup.py setup.cfg $(STAMP_REQS)
	@key=$$(cat setup.py setup.cfg | sha256sum | cut -d' ' -f1); \
	if $(call stamp_is_current,$@,key) && [ -x $(VENV)/bin/sagtwin ]; then touch $@; exit 0; fi; \
	echo "$(PIP) install --no-deps --no-build-isolation -e ."; \
	$(PIP) install --no-deps --no-build-isolation -e .; \
	echo "$$key" > $@

# Two bugs of the ros-* wheels: their exported CMake targets name the include dirs of the
# manylinux build machine. Point them at this interpreter and this numpy. Idempotent (sed only
# rewrites what still contains /opt/python/cp311-cp311). Re-run after every pip install.
$(STAMP_PATCH): $(STAMP_REQS)
	@inc=$$($(PY) -c 'import sysconfig; print(sysconfig.get_paths()["include"])'); \
	npinc=$$($(PY) -c 'import numpy; print(numpy.get_include())'); \
	files=$$(grep -l -F '/opt/python/cp311-cp311/' $(VENV)/share/*/cmake/*.cmake || true); \
	if [ -n "$$files" ]; then \
	  echo "make: patching wheel include paths in $$(echo $$files | wc -w) cmake files"; \
	  sed -i -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#$$npinc#g" \
	         -e "s#/opt/python/cp311-cp311/include/python3.11#$$inc#g" $$files; \
	fi; \
	touch $@

$(STAMP_MSGS): $(STAMP_PATCH) $(MSG_FILES)
	@key=$$( { sha256sum requirements.txt; find msg_defs -type f -print0 | sort -z | xargs -0 sha256sum; } \
	         | sha256sum | cut -d' ' -f1 ); \
	if $(call stamp_is_current,$@,key) && [ -f $(VENV)/share/$(MSG_PKG)/package.xml ]; then touch $@; exit 0; fi; \
	$(ensure_toolchain); \
	echo "make: building msg_defs/$(MSG_PKG) into .venv"; \
	cmake -S msg_defs/$(MSG_PKG) -B $(BUILD_DIR)/$(MSG_PKG) \
	      -DCMAKE_PREFIX_PATH=$(VENV) -DCMAKE_INSTALL_PREFIX=$(VENV) \
	      -DPython3_EXECUTABLE=$(PY) -DBUILD_TESTING=OFF; \
	cmake --build $(BUILD_DIR)/$(MSG_PKG) --target install -j$$(nproc); \
	echo "$$key" > $@

# ---------------------------------------------------------------- user targets

run: venv interfaces
	$(VENV)/bin/sagtwin run $(RUN_ARGS)

# pytest exit status 5 means "no tests collected": a broken test tree, so it fails too.
# The modules run on TEST_JOBS workers (pytest-xdist), one module per worker at a time: each module
# has its own ROS domain (tests/conftest.py), so two graphs never meet. TEST_JOBS=0: one process.
TEST_JOBS ?= 2
test: venv interfaces browser
	$(RUFF) check .
	$(RUFF) format --check .
	@rc=0; $(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile tests || rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make: error: pytest collected no tests" >&2; exit 1; fi; \
	exit $$rc

bench: venv interfaces
	@n=0; for f in benchmarks/bench_*.py; do \
	  [ -e "$$f" ] || continue; n=$$((n + 1)); \
	  echo "== $$f"; $(PY) "$$f"; \
	done; \
	[ $$n -gt 0 ] || echo "make: no benchmarks/bench_*.py scripts"

# The soak test of the detectors (issue 4): SOAK_DAYS simulated days of nominal operation (seed
# SOAK_SEED, not the seed 1 of the default data) through the tracking loop of the calibrated model of
# 'make run' (runs/default/model); report in runs/soak/soak.json.
SOAK_DAYS ?= 30
SOAK_SEED ?= 2
.PHONY: soak
soak: venv
	@[ -f runs/default/model/metadata.json ] || { echo "make: no runs/default/model; run 'make run' first" >&2; exit 1; }
	@mkdir -p runs/soak
	$(VENV)/bin/sagtwin soak --model runs/default/model --days $(SOAK_DAYS) --seed $(SOAK_SEED) --json runs/soak/soak.json

# Issue 13's tables: every scenario of 'sagtwin scenario' 5 times (data scenarios at 5 onsets, physics
# scenarios with 5 seeds): detection delays (median / worst), requests, retrains, false ones
# (runs/scenarios/table.md, about 5 min); then river's detectors beside ours on the same error streams
# (runs/soak/peers.md, about 4 min). Both on the model of 'make run'.
.PHONY: scenarios
scenarios: venv interfaces
	@[ -f runs/default/model/metadata.json ] || { echo "make: no runs/default/model; run 'make run' first" >&2; exit 1; }
	$(PY) benchmarks/scenario_table.py --model runs/default/model --dataset runs/default/dataset
	$(PY) benchmarks/peers_detector.py --model runs/default/model --dataset runs/default/dataset \
	  --out runs/soak/peers.md --json runs/soak/peers.json

# Issue 14's evaluation: SUPERVISE_DAYS simulated days of the reference mill on each seed of
# SUPERVISE_SEEDS (not the default data's seed 1) under the operators' y^LIM, 25 fixed y^LIM (the
# frontier) and the supervisor, and the same with the ore 10 % harder and the twin never retrained;
# on the model of 'make run'. Each seed's report, frontier and day of trends in
# runs/supervise/seed_N/ (SUPERVISE_JOBS seeds at a time, about 35-70 min per seed for 30 days),
# then all seeds pooled into one report and frontier in runs/supervise/. A seed whose report is
# newer than the model and config/supervisor.yaml is not run again (rm -r runs/supervise to redo).
SUPERVISE_DAYS ?= 30
SUPERVISE_SEEDS ?= 21 22 23 24
SUPERVISE_JOBS ?= $(shell nproc 2>/dev/null || echo 2)
SUPERVISE_RUNS := $(foreach s,$(SUPERVISE_SEEDS),runs/supervise/seed_$(s)/supervise.json)
.PHONY: supervise
supervise: venv
	@[ -f runs/default/model/metadata.json ] || { echo "make: no runs/default/model; run 'make run' first" >&2; exit 1; }
	@$(MAKE) --no-print-directory -j$(SUPERVISE_JOBS) $(SUPERVISE_RUNS)
	@if [ $(words $(SUPERVISE_SEEDS)) -gt 1 ]; then \
	  $(VENV)/bin/sagtwin supervise --pool $(patsubst %/supervise.json,%,$(SUPERVISE_RUNS)) --out runs/supervise; \
	else cat $(SUPERVISE_RUNS) >/dev/null && echo "make: one seed: its report is $(SUPERVISE_RUNS)"; fi

runs/supervise/seed_%/supervise.json: runs/default/model/metadata.json config/supervisor.yaml
	@mkdir -p runs/supervise
	$(VENV)/bin/sagtwin supervise --model runs/default/model --dataset runs/default/dataset \
	  --days $(SUPERVISE_DAYS) --seed $* --mismatch 0.1 --out runs/supervise/seed_$* > runs/supervise/seed_$*.log 2>&1 \
	  || { tail -5 runs/supervise/seed_$*.log >&2; exit 1; }
	@echo "make: seed $* done: runs/supervise/seed_$*/ (log runs/supervise/seed_$*.log)"

# Issue 10's path on the three simulated mills (config/plants: pilot, large, reference), each exported
# in its own names and units: onboard -> prepare -> identify -> evaluate -> calibrate -> bag from-csv
# -> replay -> a 30-day soak, no hand-edited config. Report: runs/mills/report.md (about 30 min).
MILLS_ARGS ?=
.PHONY: mills
mills: venv interfaces
	$(PY) benchmarks/mills_end_to_end.py $(MILLS_ARGS)

# Issue 11's chaos run (the long one; a short one is in tests/test_chaos.py): CHAOS_HOURS of tracking
# of a fresh simulated plant (seed CHAOS_PLANT_SEED) by the calibrated model of 'make run', at full
# speed, every node (expert, regulatory, narx_plant during a retrain, detector, process, recorder)
# SIGKILLed CHAOS_ROUNDS times at instants drawn from CHAOS_SEED. Its own ROS domain (not the one of
# 'make run'). Report: runs/chaos/chaos.json and the summary printed; exit 1 if anything was lost.
CHAOS_HOURS ?= 72
CHAOS_ROUNDS ?= 2
CHAOS_SEED ?= 0
CHAOS_PLANT_SEED ?= 11
CHAOS_DOMAIN ?= 43
.PHONY: chaos chaos-short
# the short chaos test alone (tests/test_chaos.py, also part of 'make test')
chaos-short: venv interfaces
	$(PY) -m pytest -q tests/test_chaos.py
chaos: venv interfaces
	@[ -f runs/default/model/metadata.json ] || { echo "make: no runs/default/model; run 'make run' first" >&2; exit 1; }
	rm -rf runs/chaos
	ROS_DOMAIN_ID=$(CHAOS_DOMAIN) $(PY) -m sagtwin_ros chaos --model runs/default/model \
	  --dataset runs/default/dataset --out runs/chaos --hours $(CHAOS_HOURS) --rounds $(CHAOS_ROUNDS) \
	  --seed $(CHAOS_SEED) --plant-seed $(CHAOS_PLANT_SEED)
# Issue 11's soak: SOAK_DAYS plant days (with the plant's events) through the whole graph at full
# speed, then the same days through simulate -> bag from-csv -> replay --max: RSS of every node,
# latency per instant, every instant and message accounted for. Report: runs/soak-graph/soak_graph.
# {json,txt,png} (about 30-60 min for 30 days on 2 cores; a new run moves the old one aside).
# SOAK_DAYS: as for 'make soak' (30).
SOAK_ARGS ?=
.PHONY: soak-graph
soak-graph: venv interfaces
	@if [ -e runs/soak-graph ]; then mv runs/soak-graph runs/soak-graph.$$(date +%Y%m%dT%H%M%S); fi
	nice -n 10 $(PY) -m sagtwin_ros graph-soak --days $(SOAK_DAYS) --out runs/soak-graph $(SOAK_ARGS)

# Issue 15's scale run: fleets of FLEET_MILLS simulated mills (sagtwin launch --fleet), each mill's
# warm-up as fast as the graph takes it, then FLEET_LIVE_HOURS at real time: instant latency (p50,
# p99, max), lost instants, RSS and CPU per mill (benchmarks/fleet_scale.py; about 40 min).
FLEET_MILLS ?= 50 200
FLEET_LIVE_HOURS ?= 0.3
.PHONY: fleet-scale
fleet-scale: venv interfaces
	@[ -f runs/default/model/metadata.json ] || { echo "make: no runs/default/model; run 'make run' first" >&2; exit 1; }
	@mkdir -p runs/fleet
	$(PY) benchmarks/fleet_scale.py --mills $(FLEET_MILLS) --live-hours $(FLEET_LIVE_HOURS) \
	  --out runs/fleet/fleet_scale.json

# DDS traffic per mill over a real link (two network namespaces, root): bytes and packets both ways
.PHONY: two-hosts-traffic
two-hosts-traffic: venv interfaces
	@[ -f runs/default/model/metadata.json ] || { echo "make: no runs/default/model; run 'make run' first" >&2; exit 1; }
	$(PY) benchmarks/two_hosts_traffic.py

lint: venv
	$(RUFF) check .
	$(RUFF) format --check .

format: venv
	$(RUFF) format .
	$(RUFF) check --fix .

clean:
	rm -rf $(BUILD_DIR) $(VENV) install log .pytest_cache .ruff_cache *.egg-info
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
