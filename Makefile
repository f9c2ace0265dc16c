# Two commands for a new user: `make run` (the main job) and `make test`.
# Each creates the local virtualenv .venv and installs what it needs on first use.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
RUNS   ?= runs

# MuJoCo's offscreen renderer without a display (works without a GPU here).
export MUJOCO_GL ?= egl

.PHONY: run test test-fast install bench lint docs clean

# pip installs uv, then PyTorch's CPU build (pip's own configuration applies: this machine's
# local wheel; elsewhere: make install TORCH_INDEX=https://download.pytorch.org/whl/cpu; an
# unpinned torch pulls a multi-GB CUDA build); uv installs the package and its extras in
# parallel (~40 s here; pip took ~3.5 min). uv reads no pip configuration: where it cannot
# reach the package index, pip installs them instead. Then every module is compiled to
# bytecode once (~30 s): where PYTHONDONTWRITEBYTECODE is set (as on the machines here), a
# process that finds no .pyc compiles what it imports from source every time, 0.56 s of
# the 1 s that numba's first kernel took to load, 1.5 s of a text's 2.6-3.2 s cold start. As
# pip's own compile step, a file that does not compile is left to fail where it is imported.
# Last, the env's numba kernels are compiled once into their cache (envs/reach.py's
# compile_kernels, ~25 s): else every process that steps an env first (each test worker, each
# study worker) compiles them itself.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet uv
	$(BIN)/pip install --quiet --no-compile torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/uv pip install --quiet --python $(BIN)/python -e ".[all,dev]" \
	  || $(BIN)/pip install --quiet -e ".[all,dev]"
	$(BIN)/python -m compileall -q -j 0 -x '/tests?/' $$($(BIN)/python -c "import sysconfig; print(sysconfig.get_path('purelib'))") src > /dev/null \
	  || true
	$(BIN)/python -c "from avmc.envs.reach import compile_kernels; compile_kernels()" \
	  || echo "the env's kernels were not compiled ahead: each process compiles them"
	touch $(STAMP)

install: $(STAMP)

# The main job: the paper's study at the quick scale (10-20 min on 2 cores, by machine) -> $(RUNS)/quick/REPORT.md
SCALE ?= quick
run: $(STAMP)
	$(BIN)/avmc reproduce --scale $(SCALE) --out $(RUNS)/$(SCALE)

# The full suite, what CI runs (4.5-7.5 min here by machine and hour, 1.5-2 more with the
# install), on TEST_WORKERS processes
# (pytest-xdist; default: the cores, at most 4; 0 runs it in this process). pytest may keep
# its assertion-rewritten test modules (tests/__pycache__) even where PYTHONDONTWRITEBYTECODE
# is set: each worker otherwise rewrites all of them on every run (~3 s of CPU each here).
TEST_WORKERS ?= $(shell n=$$(nproc 2>/dev/null || echo 2); [ $$n -gt 4 ] && n=4; echo $$n)
PYTEST = PYTHONDONTWRITEBYTECODE= $(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist worksteal
test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(PYTEST)

# The development loop: everything but the tests marked slow (38-48 s on this 2-core machine
# once pytest has its rewritten modules; ~50 s the first time in a fresh clone).
test-fast: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(PYTEST) -m "not slow"

bench: $(STAMP)
	$(BIN)/python benchmarks/env_speed.py
	$(BIN)/python benchmarks/train_speed.py
	$(BIN)/python benchmarks/learner_probe.py
	$(BIN)/python benchmarks/render_speed.py

# The numbers in the docs, from runs (after `make run`, and `make run SCALE=full` if you have it)
docs: $(STAMP)
	$(BIN)/avmc docs baselines --out docs/baselines.md
	$(BIN)/avmc docs study --study quick=$(RUNS)/quick $(if $(wildcard $(RUNS)/full/REPORT.md),full=$(RUNS)/full) --out docs/study.md

# The code is formatted by hand (aligned continuations), not by `ruff format`: lint is ruff's
# rules, the same check `make test` starts with.
lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks

clean:
	rm -rf $(VENV) $(RUNS) .pytest_cache
