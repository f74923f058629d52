VENV ?= .venv
PY := $(VENV)/bin/python
PORT ?= 8000

.PHONY: test run lint report reference reference-rest reference-ekf clean

# The environment is installed by uv where uv can be had: on a fresh machine it takes about
# half pip's time (it fetches, unpacks and byte-compiles in parallel), from the package
# sources pip is configured with (.ci/uv-args), the same versions. pip where uv fails.
$(VENV)/.installed: pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q uv && $(VENV)/bin/uv pip install -q --python $(PY) \
		--compile-bytecode $$($(PY) .ci/uv-args) -e '.[dev]' \
	|| { $(PY) -m pip install -q --upgrade pip && $(PY) -m pip install -q -e '.[dev]'; }
	touch $@

# The tests run in parallel processes (pytest-xdist; each takes free ports and temporary
# directories of its own): most of their time is spent waiting for servers, routers and
# signals, so more workers than cores pay. TEST_WORKERS=0 runs them in this process.
TEST_WORKERS ?= 4
test: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist worksteal

run: $(VENV)/.installed
	$(VENV)/bin/uvicorn service.app:app --host 127.0.0.1 --port $(PORT) --timeout-graceful-shutdown 3

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info

# The figures in README.md: test sets (seeds distinct from training's 0 and validation's
# 1000003), one per input kind (SPEC 1.4), the evaluation of every backend on each, the
# 2000-sample streams and the latency bench. `make reference` adds the class's Bayes filter
# (particle filter over the class prior, 20k particles) on the first 10 instances of each
# kind: slow (about 20 ms a step). `make reference-rest KIND=operating` runs it on the rest
# of one kind's set (ref_<kind>_rest; report_kinds merges the two: the filter is seeded
# per instance, so the parts equal one run over the whole set). `make reference-ekf` runs
# the Rao-Blackwellised class filter (class_ekf_pf: 20k parameter particles, each with an
# EKF of the state; about 12 ms a step) on every instance of each kind (ref_<kind>_ekf).
RUNS ?= runs
MODEL ?= models/meta_filter.pt
# operating_seed7: a second operating set (the first has twice the class's share of plants
# whose X2 settles above 55, 9 of 50), to show how much one set of 50 plants decides
KINDS := prbs operating slow_prbs steps sines operating_seed7
SET_prbs := --inputs prbs --n 100 --T 500 --seed 1
SET_operating := --inputs operating --n 50 --T 1000 --seed 3
SET_slow_prbs := --inputs slow_prbs --n 50 --T 500 --seed 4
SET_steps := --inputs steps --n 50 --T 500 --seed 5
SET_sines := --inputs sines --n 50 --T 1000 --seed 6
SET_operating_seed7 := --inputs operating --n 50 --T 1000 --seed 7
report: $(VENV)/.installed
	$(foreach k,$(KINDS),$(PY) -m training.dataset $(SET_$(k)) --out $(RUNS)/test_$(k).npz \
		--quiet && $(PY) -m training.evaluate --test-set $(RUNS)/test_$(k).npz \
		--out $(RUNS)/eval_$(k) --model $(MODEL) --quiet &&) true
	$(PY) -m training.dataset --n 100 --T 2000 --seed 2 --out $(RUNS)/test_T2000_seed2.npz
	$(PY) -m training.evaluate --test-set $(RUNS)/test_T2000_seed2.npz --out $(RUNS)/eval_T2000 \
		--model $(MODEL)
	$(PY) -m training.evaluate --test-set $(RUNS)/test_T2000_seed2.npz --out $(RUNS)/eval_T2000_full \
		--backends meta_filter,meta_filter_full_window --instances 0:20 --model $(MODEL)
	$(PY) -m training.report_kinds $(addprefix $(RUNS)/eval_,$(KINDS)) > $(RUNS)/kinds.md
	$(PY) -m benchmarks.latency --model $(MODEL) --steps 2000 --json $(RUNS)/bench.json

reference: $(VENV)/.installed
	$(foreach k,$(KINDS),$(PY) -m training.dataset $(SET_$(k)) --out $(RUNS)/test_$(k).npz \
		--quiet && $(PY) -m training.evaluate --test-set $(RUNS)/test_$(k).npz \
		--out $(RUNS)/ref_$(k) --backends class_pf --instances 0:10 --quiet --no-figures &&) true

reference-rest: $(VENV)/.installed
	$(PY) -m training.dataset $(SET_$(KIND)) --out $(RUNS)/test_$(KIND).npz --quiet
	$(PY) -m training.evaluate --test-set $(RUNS)/test_$(KIND).npz --out $(RUNS)/ref_$(KIND)_rest \
		--backends class_pf --instances 10: --quiet --no-figures

reference-ekf: $(VENV)/.installed
	$(foreach k,$(KINDS),$(PY) -m training.dataset $(SET_$(k)) --out $(RUNS)/test_$(k).npz \
		--quiet && $(PY) -m training.evaluate --test-set $(RUNS)/test_$(k).npz \
		--out $(RUNS)/ref_$(k)_ekf --backends class_ekf_pf --quiet --no-figures &&) true
