# pmrs — the two commands:
#   make demo   run the main job on the built-in default scene
#   make test   run every check (fmt, clippy, cargo test, ruff, mypy, pytest)
# Both create or reuse a virtual environment ($(VENV), default .venv), install the pinned
# Python requirements (requirements.lock: torch 2.11.0 from the package index), build the Rust
# extension in release mode, then run. Re-running with nothing changed takes seconds.

VENV ?= .venv
PYTHON ?= python3
PY := $(VENV)/bin/python
DEPS_STAMP := $(VENV)/.pmrs-deps
EXT_STAMP := $(VENV)/.pmrs-ext
# The standalone evaluation binary (pm-eval, crates/pm-apr/src/bin/pm-eval.rs).
EVAL_BIN := target/release/pm-eval
CARGO ?= cargo
PYTEST_ARGS ?=
CARGO_ARGS ?= --workspace
BENCH_ARGS ?=
FUZZ_ARGS ?= --cases 10000

# torch-sys links against the venv's torch (no libtorch download); rpaths come from build.rs.
# $(VENV)/libtorch is a link to that torch made with the venv (whatever its Python version),
# the same path .cargo/config.toml gives plain `cargo` calls, so the two never rebuild
# torch-sys for each other.
export LIBTORCH = $(abspath $(VENV))/libtorch
export LIBTORCH_CXX11_ABI = 1
export PYO3_PYTHON = $(abspath $(PY))
export PATH := $(abspath $(VENV))/bin:$(PATH)

RUST_SOURCES := Cargo.toml $(wildcard Cargo.lock) $(shell find crates build-support -name '*.rs' -o -name 'Cargo.toml' 2>/dev/null)

.PHONY: demo test env build fmt lint rust-test py-test bench bench-render bench-apr fuzz clean

demo: build
	$(PY) -m pmrs.demo

test: build
	$(CARGO) fmt --all --check
	$(CARGO) clippy --release --workspace --all-targets --locked -- -D warnings
	$(CARGO) test --release --workspace --locked
	$(PY) -m ruff check python tests benchmarks
	$(PY) -m mypy
	$(PY) -m pytest -q $(PYTEST_ARGS)

env: $(DEPS_STAMP)

$(DEPS_STAMP): requirements.lock
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.lock
	ln -sfn "$$($(PY) -c 'import pathlib, sysconfig; print(pathlib.Path(sysconfig.get_paths()["purelib"], "torch"))')" $(VENV)/libtorch
	@touch $@

# (also for venvs made before the link existed)
$(VENV)/libtorch: | $(DEPS_STAMP)
	ln -sfn "$$($(PY) -c 'import pathlib, sysconfig; print(pathlib.Path(sysconfig.get_paths()["purelib"], "torch"))')" $@

build: $(EXT_STAMP) $(EVAL_BIN)

# maturin builds the extension in place (python/pmrs/_core.*.so); a .pth file puts python/ on
# the venv's path (an editable install without re-resolving the dependencies each time).
$(EXT_STAMP): $(DEPS_STAMP) $(RUST_SOURCES) pyproject.toml | $(VENV)/libtorch
	@test -d "$$LIBTORCH/lib" || { echo "error: no torch package at $$LIBTORCH; remove $(DEPS_STAMP) and retry" >&2; exit 1; }
	VIRTUAL_ENV=$(abspath $(VENV)) $(VENV)/bin/maturin develop --release --locked --skip-install
	$(PY) -c "import sysconfig, pathlib; pathlib.Path(sysconfig.get_paths()['purelib'], 'pmrs.pth').write_text('$(abspath python)\\n')"
	printf '#!/bin/sh\nexec "%s" -m pmrs "$$@"\n' "$(abspath $(PY))" > $(VENV)/bin/pmrs && chmod +x $(VENV)/bin/pmrs
	@touch $@

# pm-eval: a plain binary (no Python at run time), built with the same libtorch.
$(EVAL_BIN): $(DEPS_STAMP) $(RUST_SOURCES) | $(VENV)/libtorch
	@test -d "$$LIBTORCH/lib" || { echo "error: no torch package at $$LIBTORCH; remove $(DEPS_STAMP) and retry" >&2; exit 1; }
	$(CARGO) build --release --locked -p pm-apr --bin pm-eval
	@touch $@

# Pieces of `make test`, for development: e.g. make rust-test CARGO_ARGS="-p pm-render se3"
rust-test: $(DEPS_STAMP) | $(VENV)/libtorch
	$(CARGO) test --release --locked $(CARGO_ARGS)

py-test: build
	$(PY) -m pytest -q $(PYTEST_ARGS)

# Fuzzing of every parser a user's file reaches (tests/fuzz.py; `make test` runs a short
# seeded run). FUZZ_ARGS="--minutes 30" for a time budget, "--targets colmap_bin,png" for some.
fuzz: build
	$(PY) tests/fuzz.py $(FUZZ_ARGS)

# Benchmarks (timings are measured here, never asserted in tests).
bench-render: $(DEPS_STAMP) | $(VENV)/libtorch
	$(CARGO) bench --locked -p pm-render $(BENCH_ARGS)

# The hash encoding's fused kernels against its tch implementation (criterion).
bench-apr: $(DEPS_STAMP) | $(VENV)/libtorch
	$(CARGO) bench --locked -p pm-apr --bench hashgrid $(BENCH_ARGS)

# Every benchmark, written into BENCHMARKS.md (about 2.5 hours since the accuracy section's
# 3 seeds, not yet timed whole; BENCH_ARGS=--quick: much shorter; BENCH_ARGS="--only
# fields,render" for some sections).
bench: build
	$(PY) benchmarks/run_all.py $(BENCH_ARGS)

fmt:
	$(CARGO) fmt --all

lint: $(DEPS_STAMP) | $(VENV)/libtorch
	$(CARGO) clippy --release --workspace --all-targets --locked -- -D warnings
	$(PY) -m ruff check python tests benchmarks
	$(PY) -m mypy

clean:
	rm -rf target $(EXT_STAMP)
