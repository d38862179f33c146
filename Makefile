# soc_cli — make run: the paper's pipeline on configs/heat1d_paper.yaml; make test: the test suite.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
SOC    := $(BIN)/soc
CONFIG ?= configs/heat1d_paper.yaml
RUN    := runs/$(basename $(notdir $(CONFIG)))
SMOKE  := configs/heat1d_smoke.yaml
SMOKE_RUN := runs/heat1d_smoke

.PHONY: dev-controlgym run smoke test test-heavy test-paper bench bench-huge bench-executors bench-controlgym install dev clean examples

# --- environments -------------------------------------------------------------------------
$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	@touch $@

$(VENV)/.installed-dev: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[dev,dask]'
	@touch $@ $(VENV)/.installed

install: $(VENV)/.installed
dev: $(VENV)/.installed-dev

# controlgym without torch and with this numpy (controlgym 1.0 declares both; the adapter needs
# neither): its tests then run instead of skipping. CI tries it and goes on without it.
dev-controlgym: $(VENV)/.installed-dev
	$(BIN)/python -m pip install --quiet --no-deps controlgym==1.0.0 gymnasium==0.29.1 farama-notifications

# --- the pipeline, as file targets: a stage reruns when its config or upstream artifact changed
$(RUN)/nominal.h5: $(CONFIG) $(VENV)/.installed
	$(SOC) optimize --config $(CONFIG) --run-dir $(RUN)

$(RUN)/rom.h5: $(RUN)/nominal.h5
	$(SOC) identify --config $(CONFIG) --run-dir $(RUN)

$(RUN)/gains.h5: $(RUN)/rom.h5
	$(SOC) design --config $(CONFIG) --run-dir $(RUN)

$(RUN)/evaluation.h5: $(RUN)/gains.h5
	$(SOC) evaluate --config $(CONFIG) --run-dir $(RUN)

run: $(RUN)/evaluation.h5
	@echo "report: $(RUN)/report.md"

smoke: $(VENV)/.installed
	$(MAKE) run CONFIG=$(SMOKE)

# --- example simulators in other languages (docs/models.md "A simulator as a child process") -----------------
examples:
	@command -v $(CC) >/dev/null || { echo "make examples: no C compiler ($(CC)) found"; exit 1; }
	$(MAKE) -C examples/heat1d_c

# --- checks ----------------------------------------------------------------------------------
test: $(VENV)/.installed-dev
	$(BIN)/python -m pytest -q -m 'not slow and not heavy'

# real processes, signals, pools, kills and the cube's pipeline (tests/conftest.py): CI runs it too
test-heavy: $(VENV)/.installed-dev
	$(BIN)/python -m pytest -q -m heavy

test-paper: $(VENV)/.installed-dev
	$(BIN)/python -m pytest -q -m slow

bench: $(VENV)/.installed-dev
	$(BIN)/python bench/run.py --out runs/bench.json

bench-huge: $(VENV)/.installed-dev
	$(BIN)/python bench/run.py --huge --out runs/bench_huge.json

# local vs processes vs dask, 2 workers: a slow plugin's stages, and heat1d's overhead (docs/executors.md)
bench-executors: $(VENV)/.installed-dev
	$(BIN)/python bench/executors.py --pod --out runs/bench_executors.json

# controlgym's benchmark systems: controlgym's LQG, the exact TV-LQG and soc's pipeline (docs/models.md
# "controlgym"; needs controlgym: pip install controlgym==1.0.0 --no-deps gymnasium==0.29.1; ~25 min)
bench-controlgym: $(VENV)/.installed-dev
	$(BIN)/python bench/controlgym_table.py --soc --out runs/controlgym_table.json

clean:
	rm -rf $(VENV) runs/*/ .pytest_cache
