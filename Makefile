# Two commands matter: `make demo` (the whole job end to end) and `make test` (the suite).
# Both create .venv and install the pinned dependencies on first use.

PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_DIR ?= demo_out

.PHONY: demo test lint bench bench-accuracy setup clean

$(STAMP): pyproject.toml requirements.lock
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (Python >= 3.11)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.lock
	$(PY) -m pip install -q --no-deps -e .
	@touch $@

setup: $(STAMP)

demo: $(STAMP)
	$(PY) tools/demo.py --out $(DEMO_DIR)

test: $(STAMP)
	$(PY) -m pytest -q --durations=15 tests

lint: $(STAMP)
	$(VENV)/bin/ruff check unloc_core unloc_stream tools tests

bench: $(STAMP)
	$(PY) tools/bench/mcap_io.py
	$(PY) tools/bench/convert.py
	$(PY) tools/bench/model.py
	$(PY) tools/bench/score.py
	$(PY) tools/bench/pipeline.py

bench-accuracy: $(STAMP)
	$(PY) tools/bench/accuracy.py --out bench_out/accuracy

clean:
	rm -rf $(VENV) $(DEMO_DIR) .pytest_cache
