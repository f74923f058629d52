VENV ?= .venv
PY := $(VENV)/bin/python
PORT ?= 8000

.PHONY: test run lint report clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

test: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q

run: $(VENV)/.installed
	$(VENV)/bin/uvicorn service.app:app --host 127.0.0.1 --port $(PORT)

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info

# The figures in README.md: test sets (seeds distinct from training's 0 and validation's
# 1000003), the evaluation of every backend, the 2000-sample streams and the latency bench.
RUNS ?= runs
report: $(VENV)/.installed
	$(PY) -m training.dataset --n 100 --T 500 --seed 1 --out $(RUNS)/test_T500_seed1.npz
	$(PY) -m training.evaluate --test-set $(RUNS)/test_T500_seed1.npz --out $(RUNS)/eval_T500
	$(PY) -m training.dataset --n 100 --T 2000 --seed 2 --out $(RUNS)/test_T2000_seed2.npz
	$(PY) -m training.evaluate --test-set $(RUNS)/test_T2000_seed2.npz --out $(RUNS)/eval_T2000
	$(PY) -m training.evaluate --test-set $(RUNS)/test_T2000_seed2.npz --out $(RUNS)/eval_T2000_full \
		--backends meta_filter,meta_filter_full_window --instances 0:20
	$(PY) -m service.bench --steps 2000 --json $(RUNS)/bench.json
