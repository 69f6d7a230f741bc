# Every target creates .venv and installs the project on a machine that has only python3.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# the test suite on 2 workers (pytest-xdist); they share numba's cache of compiled kernels; tests
# of one xdist_group run on one worker (they share a module fixture: the fleet tests)
WORKERS ?= 2
LOCK   := requirements.lock
UV_COMPILE = --quiet pyproject.toml --extra test --generate-hashes --no-annotate --no-header \
	--universal --python-version 3.11

.PHONY: install test check demo bench lock clean fmus

# the locked versions with their hashes (by uv, about 7 s here; where uv cannot be had or
# fails, by pip, about 50 s: the same wheels by their hashes), then the project itself without
# dependencies
UV_VERSION := 0.13.15
$(STAMP): pyproject.toml $(LOCK)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	( $(BIN)/python -m pip install --quiet uv==$(UV_VERSION) && \
	  $(BIN)/uv pip install --quiet --python $(BIN)/python --require-hashes -r $(LOCK) ) || \
	  $(BIN)/python -m pip install --quiet --require-hashes -r $(LOCK)
	$(BIN)/python -m pip install --quiet --no-deps -e .
	@# the C export's back-to-back tests need a C compiler; without a system one, use zig's
	command -v cc >/dev/null 2>&1 || command -v gcc >/dev/null 2>&1 || command -v clang >/dev/null 2>&1 || \
	  $(BIN)/python -m pip install --quiet ziglang
	touch $(STAMP)

install: $(STAMP)

# the whole suite (CI runs this)
test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(WORKERS) --dist loadgroup

# a fast subset for the development loop: everything not marked slow
check: $(STAMP)
	$(BIN)/python -m pytest -q -n $(WORKERS) --dist loadgroup -m "not slow"

demo: $(STAMP)
	$(BIN)/ocm run examples/paper.toml --out results/paper --overwrite

# the test FMUs of examples/fmu (built from C here; ocm.jobs.fmu_build)
fmus: $(STAMP)
	$(BIN)/python -m ocm.jobs.fmu_build examples/fmu

bench: $(STAMP)
	$(BIN)/python benchmarks/closed_loop.py

# re-resolve the lock file from pyproject.toml's ranges with uv (in a throwaway venv); the
# header comment of the lock file is kept
lock:
	$(PYTHON) -m venv .venv-lock
	.venv-lock/bin/python -m pip install --quiet uv
	sed -n '/^#/p' $(LOCK) > $(LOCK).head
	cp $(LOCK) $(LOCK).body  # uv keeps the pins of its output file
	.venv-lock/bin/uv pip compile $(UV_COMPILE) $(UPGRADE) -o $(LOCK).body
	cat $(LOCK).head $(LOCK).body > $(LOCK)
	rm -rf .venv-lock $(LOCK).head $(LOCK).body

clean:
	rm -rf $(VENV) results .pytest_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
