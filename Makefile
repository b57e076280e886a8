# gripd: `make run` and `make test` work from a fresh clone; both set up .venv first.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CONFIG ?= configs/sim.yaml

.PHONY: all venv run simulate test lint typecheck unit hil bench clean stress-test

all: test

include tests/hil/vm/vm.mk

# (Re)create the venv when it is missing, broken, or older than pyproject.toml.
$(STAMP): pyproject.toml
	@if ! $(BIN)/python -c 'import sys' >/dev/null 2>&1; then \
	  echo "creating $(VENV)"; rm -rf $(VENV); $(PYTHON) -m venv $(VENV); fi
	@mkdir -p build
	@echo "installing gripd and its dependencies into $(VENV) (log: build/pip.log)"
	@$(BIN)/python -m pip install --upgrade pip >build/pip.log 2>&1 && \
	  GRIPD_PURE_PYTHON=1 $(BIN)/python -m pip install -e '.[dev]' >>build/pip.log 2>&1 || \
	  { tail -30 build/pip.log; echo "pip install failed: see build/pip.log"; exit 1; }
	@touch $(STAMP)

# The control thread's modules compiled by mypyc (setup.py): rebuilt when one changes
# (until then gripd imports the pure-Python sources: gripd/__init__.py).  The first
# install above is pure Python; this one compiles without build isolation, because
# mypyc type-checks the sources and needs the venv's numpy, pydantic and stubs.  No
# compiler (or a module mypyc refuses): a warning, and gripd runs pure Python.
KERNEL_SRCS := setup.py gripd/control/*.py gripd/safety.py gripd/supervisor.py gripd/ring.py sim/rig.py drivers/base.py drivers/calibration.py drivers/sim.py
KERNELS := build/.kernels
$(KERNELS): $(STAMP) $(KERNEL_SRCS)
	@echo "compiling the control thread's modules (mypyc; log: build/kernels.log)"
	@$(BIN)/python -m pip install --no-deps --no-build-isolation -e . >build/kernels.log 2>&1 || \
	  { tail -30 build/kernels.log; echo "pip install failed: see build/kernels.log"; exit 1; }
	@grep -h '^gripd: ' build/kernels.log || true
	@touch $(KERNELS)

venv: $(STAMP) $(KERNELS)

# The daemon's main job on the embedded simulated rig: one grasp-and-move cycle in
# real time, then it keeps serving (Zenoh API on loopback) until Ctrl-C.
run: venv
	$(BIN)/gripd run --config $(CONFIG) --cycle --out out/run

simulate: venv
	$(BIN)/gripd simulate --config $(CONFIG) --out out/simulate

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# mypy cannot follow setuptools' editable import hook for the drivers/ and sim/
# mapping, so it checks a symlink tree shaped like the installed package.
typecheck: venv
	@rm -rf build/typecheck && mkdir -p build/typecheck/gripd
	@for f in gripd/*; do ln -s "$(CURDIR)/$$f" build/typecheck/gripd/; done
	@ln -s "$(CURDIR)/drivers" build/typecheck/gripd/drivers
	@ln -s "$(CURDIR)/sim" build/typecheck/gripd/sim
	cd build/typecheck && $(CURDIR)/$(BIN)/mypy --config-file $(CURDIR)/pyproject.toml -p gripd

# Random order (pytest-randomly), a new seed each run: no test may depend on another.
# One pytest-xdist worker per CPU (at most 4): most tests wait on daemons (serially the
# stage kept one of this host's 2 CPUs 70 % busy).  `make unit UNIT_SEED=N` repeats an order
# (exactly with UNIT_JOBS=0: one process, no workers); plain `pytest` keeps the file order.
ifndef UNIT_SEED
UNIT_SEED := $(shell echo $$RANDOM)
endif
UNIT_JOBS ?= $(shell n=$$(nproc); [ $$n -gt 4 ] && n=4; echo $$n)
unit: venv
	@echo "unit: random order, --randomly-seed=$(UNIT_SEED), $(UNIT_JOBS) workers (make unit UNIT_SEED=$(UNIT_SEED) repeats it)"
	$(BIN)/python -m pytest -q --ignore=tests/hil -p randomly --randomly-seed=$(UNIT_SEED) \
	  -n $(UNIT_JOBS) --dist worksteal

# Hardware-in-the-loop: gripd and the board emulator as two processes over vcan.  Natively
# where this kernel can make vcan; otherwise inside the qemu VM of tests/hil/vm (kernel and
# qemu from Debian packages, cached under build/vcanvm).  GRIPD_HIL_REQUIRED=1 turns any
# reason the suite cannot run into a failure: it is never skipped silently.
# Every run is on the stepped clock (plant time): the same ticks on any host.  The
# `gripd simulate` references are computed here first, on the host (a minute each in the VM).
# The VM's time limit is a harness bound, not a verdict on speed: the stage took 2.2-2.4
# min on this 2-vCPU host idle (pytest 75-86 s in the VM, three fresh clones of 4b8eeb7
# and a2ffb16), 4.7-4.8 min beside a busy loop per CPU (pytest 197-212 s).
HIL_OUT := build/hil-out
HIL_PYTEST := $(BIN)/python -m pytest -q -p no:cacheprovider --junitxml=$(HIL_OUT)/hil.xml tests/hil
hil: venv
	@mkdir -p $(HIL_OUT)
	@$(BIN)/python -m tests.hil.refs $(HIL_OUT)
	@if $(VCANVM_NATIVE) -q; then echo "hil: native vcan"; \
	  for i in 0 1; do ip link show vcan$$i >/dev/null 2>&1 || \
	    { ip link add dev vcan$$i type vcan && ip link set up vcan$$i; } || exit 1; done; \
	  GRIPD_HIL_REQUIRED=1 GRIPD_HIL_OUT=$(HIL_OUT) $(HIL_PYTEST); \
	else echo "hil: no native vcan ($$($(VCANVM_NATIVE) 2>&1)); running inside the vcan VM"; \
	  GRIPD_HIL_REQUIRED=1 VCANVM_NVCAN=2 VCANVM_MEM=2048 VCANVM_TIMEOUT=2400 \
	    VCANVM_RW_DIRS=$(HIL_OUT) $(VCANVM) $(HIL_PYTEST); fi

test: lint typecheck unit hil

# The unit and HIL stages beside one busy loop per CPU, then again held to half the
# CPUs' time by a cpu cgroup quota (where this user may make one): tests/stress.sh.
stress-test: venv
	MAKE="$(MAKE)" tests/stress.sh

# Every benchmark in turn (tests/bench/run_all.py; JSON under build/bench/), then issue 12's
# figures of the run in one table (tests/bench/summary.py): gripd simulate's old and new
# real-time factors with each run's reference workload, the control thread's compute p50/p99
# on the sim driver beside the same run's cyclictest, batch cycles per minute.  Last measured
# (docs/control.md section 11: `make bench BENCH_ARGS="--only sim_rtf --only loop_latency"`
# at 040af07 on this 2-vCPU host, load ~1): new/old 13.2-13.5x (new 1857x, reference
# 21-22 ms), compute p50 3 / p99 14 µs at FIFO 80 (26 µs without the rehearsal; cyclictest
# p99 44 µs), 7052 cycles/min.
# `make bench BENCH_ARGS="--only sim_rtf --only loop_latency"` runs just those two.
bench: venv
	$(BIN)/python -m tests.bench.run_all $(BENCH_ARGS)

clean:
	rm -rf build out .pytest_cache .mypy_cache .ruff_cache
