# Every target sets itself up: a fresh clone needs nothing but python3.11.
PY      := .venv/bin/python
PIP     := .venv/bin/pip
STAMP   := .venv/.installed
SHARED  ?= ../shared

.PHONY: setup test lint demo weights bench screenshot clean

$(PY):
	python3.11 -m venv .venv || python3 -m venv .venv
	$(PIP) install -q --upgrade pip

# torch first and exactly 2.13.0: that spelling takes the CPU build on this machine's disk.
$(STAMP): $(PY) pyproject.toml
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

lint: $(STAMP)
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .
	.venv/bin/mypy models app clients

test: lint
	$(PY) -m pytest -q

demo: $(STAMP)
	$(PY) -m app.demo --shared $(SHARED)

weights: $(STAMP)
	$(PY) -m models.train.default_weights --shared $(SHARED)

# every figure of BENCHMARKS.md; the numbers land in runs/bench/*.json
bench: $(STAMP)
	$(PY) -m bench.synth_speed
	$(PY) -m bench.vo_accuracy --shared $(SHARED)
	$(PY) -m bench.vo_scale --shared $(SHARED)
	$(PY) -m bench.vo_conditions --shared $(SHARED) --conditions overcast,dusk,traffic --lane --reject-moving both
	$(PY) -m bench.vo_moving --shared $(SHARED)
	$(PY) -m bench.vo_drift --shared $(SHARED)
	$(PY) -m bench.reloc --shared $(SHARED)
	$(PY) -m bench.reloc_conditions --shared $(SHARED) --estimate-mount 150 --answers
	$(PY) -m bench.reloc_refine --shared $(SHARED)
	$(PY) -m bench.index_places --shared $(SHARED)
	$(PY) -m bench.speed
	$(PY) -m bench.ingest
	$(PY) -m bench.reloc_latency
	$(PY) -m bench.cost_curves
	$(PY) -m bench.shared_map --shared $(SHARED)
	$(PY) -m bench.shared_map --shared $(SHARED) --parts lane --json runs/bench/shared_map_lane.json
	$(PY) -m bench.shared_map --shared $(SHARED) --parts evening,dusk,fog,winter --json runs/bench/shared_map_conditions.json
	$(PY) -m bench.demo_streets --reject-moving both
	$(PY) -m bench.drift_sources --shared $(SHARED)
	$(PY) -m bench.speed_smoothing
	$(PY) -m bench.load
	$(PY) -m bench.replicas

# README's docs/viewer.png: the browser test's steps on a small rendered map (needs chromium)
screenshot: $(STAMP)
	$(PY) -m tests.utils.viewer_shot docs/viewer.png

clean:
	rm -rf .venv .pytest_cache .mypy_cache .ruff_cache
