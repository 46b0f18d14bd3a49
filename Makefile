# Two commands on a fresh machine: `make demo` and `make test`. Both create .venv on first use, from the lock.
VENV   ?= .venv
PYTHON ?= python3
LOCK   := requirements.lock
# every extra: their tests run in CI too (tools/lock.py checks the lock covers each of them)
EXTRAS := dev,ray,onnx,docs,tensorboard,rtc,aot,pyrtc
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml $(LOCK) | cksum | cut -d' ' -f1)
# one BLAS/OpenMP thread: the simulation's small products only wait on threads (measured 1,267 s -> 68 s)
THREADS := OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
PYTEST  := $(THREADS) $(VENV)/bin/python -m pytest

.PHONY: demo test check lint docs setup lock bench clean oopao-venv

# The environment is the lock, exactly: a new .venv whenever the lock or pyproject.toml changes, every locked
# package installed without resolving (--no-deps), pip and setuptools at their locked versions, po4ao itself
# editable without build isolation (so its build uses the locked setuptools too), then `pip check`.
$(STAMP): pyproject.toml $(LOCK)
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --no-deps $$(grep -E '^(pip|setuptools)==' $(LOCK))
	# the CPU build of torch first (on local disk here), pinned: an unpinned torch would pull a CUDA build
	$(VENV)/bin/python -m pip install --quiet --no-deps $$(grep -E '^torch==' $(LOCK))
	$(VENV)/bin/python -m pip install --quiet --no-deps -r $(LOCK)
	$(VENV)/bin/python -m pip install --quiet --no-deps --no-build-isolation -e .
	$(VENV)/bin/python -m pip check
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/po4ao train --preset small --seed 0 --frames 7500

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks tools
	$(VENV)/bin/mypy src

# the fast tier: lint, types and the unit tests (everything not marked e2e)
check: lint
	$(PYTEST) -n 2 -m "not e2e"

# both tiers on the two cores (one worker each), the soft real-time loops alone, then the docs site in strict mode
test: lint
	$(PYTEST) -n 2 --dist loadfile -m "not solo"
	$(PYTEST) -m solo
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet --site-dir .site-check
	rm -rf .site-check

# the docs site (strict: a broken link or reference fails), into site/
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir site

# Re-resolve every dependency from the ranges in pyproject.toml (the newest the registry serves within them) in a
# throw-away environment, and write it to the lock. A deliberate change: run `make test` on it, commit both.
lock:
	rm -rf .venv-lock
	$(PYTHON) -m venv .venv-lock
	.venv-lock/bin/python -m pip install --quiet --upgrade pip setuptools
	.venv-lock/bin/python -m pip install --quiet torch==2.13.0
	.venv-lock/bin/python -m pip install --quiet -e '.[$(EXTRAS)]'
	.venv-lock/bin/python -m pip check
	.venv-lock/bin/python tools/lock.py write .venv-lock
	rm -rf .venv-lock

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/frame_cost.py
	$(VENV)/bin/python benchmarks/control_latency.py
	$(VENV)/bin/python benchmarks/training_time.py
	$(VENV)/bin/python benchmarks/paired_threads.py

# benchmarks/oopao_loop.py's own environment: the lock, then OOPAO and its own dependencies, pinned, without resolving
oopao-venv:
	rm -rf .venv-oopao
	$(PYTHON) -m venv .venv-oopao
	.venv-oopao/bin/python -m pip install --quiet --no-deps $$(grep -E '^(pip|setuptools)==' $(LOCK))
	.venv-oopao/bin/python -m pip install --quiet --no-deps $$(grep -E '^torch==' $(LOCK))
	.venv-oopao/bin/python -m pip install --quiet --no-deps -r $(LOCK) -r benchmarks/oopao-requirements.txt
	.venv-oopao/bin/python -m pip install --quiet --no-deps --no-build-isolation -e .
	.venv-oopao/bin/python -m pip check

clean:
	rm -rf $(VENV) .venv-lock .venv-oopao runs .pytest_cache site .site-check
