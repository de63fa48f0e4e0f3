# Two commands do all the set-up: `make rehearse` (the main job) and `make test`.
# Both create .venv on first use from python3 (3.11 or newer).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# Every third-party package, the extras' too, pinned with hashes (uv pip compile); `make lock` refreshes it.
# Installed with --no-deps: the lock is the whole set, so pip has nothing to resolve (and must not
# pull in what lock-overrides.txt leaves out).
LOCK   := requirements.lock
EXTRAS := kernels plots live cluster analysis test

.PHONY: rehearse test test-vcan lint simulate reproduce bench campaign clean lock c-autopilot

$(STAMP): pyproject.toml $(LOCK)
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "need Python 3.11 or newer, found " + sys.version.split()[0])'
	@$(PYTHON) -m venv $(VENV) || { echo "python3 -m venv failed: on Debian, apt-get install python3-venv"; exit 1; }
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-deps --require-hashes -r $(LOCK)
	$(BIN)/python -m pip install --quiet --no-deps -e .
	@touch $(STAMP)

# Re-resolve the lock from pyproject.toml (newest releases that fit; review the diff, then make test).
lock: $(STAMP)
	$(BIN)/python -m pip install --quiet uv
	$(BIN)/uv pip compile pyproject.toml $(foreach e,$(EXTRAS),--extra $(e)) --generate-hashes \
		--python-version 3.11 --universal --override lock-overrides.txt --upgrade -o $(LOCK)

rehearse: $(STAMP)
	$(BIN)/hil rehearse --scenario paper-nominal --transport mavlink --mode realtime --rt auto --out out/rehearsal.mcap

# The tests that measure no time run on every core first (tests/conftest.py: PARALLEL_MODULES),
# then the rest one at a time, with the vcan and two-host tests and the VM route beside them
# (test-vcan, through tools/alongside: their output follows; on a machine busy with other work,
# after them and at a raised priority), in a VM of one CPU where there is no vcan0; `pytest`
# alone runs them all one at a time. Each half prints its slowest tests (--durations), so a CI
# run near its time limit says where it went. (`make`, not $(MAKE), in that line: make -n would
# run a line that holds $(MAKE).)
test: $(STAMP)
	$(BIN)/ruff check .
	@$(MAKE) --no-print-directory c-autopilot
	$(BIN)/pytest -m parallel -n auto --dist loadfile --durations=15
	@tools/alongside --when-idle 60 --busy-nice -10 "HIL_VCAN_VM_CPUS=1 make --no-print-directory test-vcan" $(BIN)/pytest -m "not parallel" --durations=25 --ignore=$(VM_ROUTE_TEST)

# The C reference autopilot (examples/c-autopilot): the MAVLink C library and its tables generated
# from the pinned pymavlink and the Python autopilot, built with the system C compiler.
c-autopilot: $(STAMP)
	@$(MAKE) --no-print-directory -C examples/c-autopilot PYTHON=$(abspath $(BIN)/python)

# The vcan and two-host tests: natively where the kernel has vcan0 (and veth, bridge, vxcan,
# sch_netem), else in a VM (tools/vcan-vm), else a loud skip. Then docs/can.md's VM route, run
# from the host as a user types it (it skips itself where vcan0 is here or qemu cannot be had):
# in this stage, not the serial half's, so that its VM never runs beside this stage's.
VM_TESTS := tests/vcan tests/two_hosts
VM_ROUTE_TEST := tests/test_can_vm_route.py
HAS_VCAN0 := $(BIN)/python -c 'from protocols.can_link import vcan0_available as v; raise SystemExit(not v())'
test-vcan: $(STAMP)
	@if $(HAS_VCAN0) 2>/dev/null; then \
		echo "vcan0 is here: running the vcan and two-host tests natively"; \
		$(BIN)/pytest -p no:cacheprovider --color=no $(VM_TESTS); \
	elif command -v qemu-system-x86_64 >/dev/null 2>&1 || [ "$$(id -u)" = 0 ]; then \
		echo "no SocketCAN here: running the vcan and two-host tests in a VM (tools/vcan-vm, a few minutes)"; \
		echo "(kernels interpreted there: compiling on the emulated CPU would take minutes, and the VM checks function, not speed)"; \
		LAUNCH_HIL_JIT=0 tools/vcan-vm $(BIN)/pytest -p no:cacheprovider --color=no $(VM_TESTS); \
	else \
		echo "*******************************************************************************"; \
		echo "*** SKIPPED the vcan and two-host tests: no vcan0 and no qemu to make one.   ***"; \
		echo "*** as root: apt-get install qemu-system-x86 busybox-static kmod cpio can-utils ***"; \
		echo "*******************************************************************************"; \
	fi
	$(BIN)/pytest -p no:cacheprovider --color=no $(VM_ROUTE_TEST)

# The second main job: a 10,000-case dispersion campaign, PD against fuzzy (about 15 s here).
# Each run replaces the previous results in out/campaigns/coupled-dispersions.
campaign: $(STAMP)
	rm -rf out/campaigns/coupled-dispersions
	$(BIN)/hil campaign run campaigns/coupled-dispersions.toml --out out/campaigns/coupled-dispersions

lint: $(STAMP)
	$(BIN)/ruff check .

simulate: $(STAMP)
	$(BIN)/hil simulate --scenario paper-nominal

reproduce: $(STAMP)
	$(BIN)/hil reproduce --out docs/reproduction

bench: $(STAMP)
	$(BIN)/hil bench sim
	$(BIN)/hil bench codecs
	$(BIN)/hil bench loop

clean:
	rm -rf $(VENV) out .pytest_cache examples/c-autopilot/build
