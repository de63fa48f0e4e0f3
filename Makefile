# Two commands do all the set-up: `make rehearse` (the main job) and `make test`.
# Both create .venv on first use from python3 (3.11 or newer).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: rehearse test lint simulate reproduce bench clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "need Python 3.11 or newer, found " + sys.version.split()[0])'
	@$(PYTHON) -m venv $(VENV) || { echo "python3 -m venv failed: on Debian, apt-get install python3-venv"; exit 1; }
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[plots,test]'
	@touch $(STAMP)

rehearse: $(STAMP)
	$(BIN)/hil rehearse --scenario paper-nominal --transport mavlink --mode realtime --out out/rehearsal.mcap

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest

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
	rm -rf $(VENV) out .pytest_cache
