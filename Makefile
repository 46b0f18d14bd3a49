# Two commands on a fresh machine: `make demo` and `make test`. Both create .venv on first use.
VENV   ?= .venv
PYTHON ?= python3
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: demo test docs setup bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	# the CPU build of torch first (on local disk here); an unpinned torch would pull a CUDA build
	$(VENV)/bin/python -m pip install --quiet torch==2.13.0
	# the extras' tests run in CI too: install them with the dev tools
	$(VENV)/bin/python -m pip install --quiet -e '.[dev,ray,onnx,docs,tensorboard,rtc,aot,pyrtc]'
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/po4ao train --preset small --seed 0 --frames 7500

# one BLAS/OpenMP thread: the simulation's small products only wait on threads (measured 1,267 s -> 68 s)
test: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks tools
	$(VENV)/bin/mypy src
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 $(VENV)/bin/python -m pytest
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet --site-dir .site-check
	rm -rf .site-check

# the docs site (strict: a broken link or reference fails), into site/
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir site

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/frame_cost.py
	$(VENV)/bin/python benchmarks/control_latency.py
	$(VENV)/bin/python benchmarks/training_time.py
	$(VENV)/bin/python benchmarks/paired_threads.py

clean:
	rm -rf $(VENV) runs .pytest_cache site .site-check
