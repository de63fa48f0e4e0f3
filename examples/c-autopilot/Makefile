# The C reference autopilot: C99 on the MAVLink C library and the CAN layout's code, generated at
# build time from the pinned pymavlink (mavgen), protocols/hil.dbc (cantools) and the Python
# autopilot's own definitions (autopilot/c_header.py).
# Nothing generated is committed. `make` here or `make c-autopilot` at the top.
PYTHON ?= ../../.venv/bin/python
CC     ?= cc
BUILD  := build
# -ffp-contract=off: no fused multiply-add, so every operation rounds as Python's does.
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -Wpedantic -Werror -ffp-contract=off
SRC    := src/autopilot.c src/node.c src/wire_mavlink.c src/wire_can.c src/counter.c src/control.c src/params.c \
          src/gcs.c src/signing.c
HEADERS := src/node.h src/wire_mavlink.h src/wire_can.h src/counter.h src/control.h src/params.h src/gcs.h \
           src/signing.h

.PHONY: all clean

all: $(BUILD)/c-autopilot

$(BUILD)/mavlink/common/mavlink.h:
	@mkdir -p $(BUILD)
	$(PYTHON) -m pymavlink.tools.mavgen --lang=C --wire-protocol=2.0 --output=$(BUILD)/mavlink \
		"$$($(PYTHON) -c 'import os, pymavlink; print(os.path.join(os.path.dirname(pymavlink.__file__), "dialects", "v20", "common.xml"))')" >/dev/null

$(BUILD)/rig_autopilot.h: ../../autopilot/c_header.py ../../autopilot/fuzzy.py ../../autopilot/parameters.py ../../autopilot/pd.py
	@mkdir -p $(BUILD)
	cd ../.. && $(abspath $(PYTHON)) -m autopilot.c_header examples/c-autopilot/$(BUILD)/rig_autopilot.h

# The CAN layout's pack/unpack code, by cantools from the DBC (the single source of the layout).
$(BUILD)/hil.c $(BUILD)/hil.h: ../../protocols/hil.dbc
	@mkdir -p $(BUILD)
	$(PYTHON) -m cantools generate_c_source ../../protocols/hil.dbc --database-name hil --output-directory $(BUILD) >/dev/null

$(BUILD)/c-autopilot: $(SRC) $(HEADERS) $(BUILD)/rig_autopilot.h $(BUILD)/mavlink/common/mavlink.h $(BUILD)/hil.c
	$(CC) $(CFLAGS) -I$(BUILD) -isystem $(BUILD)/mavlink -o $@ $(SRC) $(BUILD)/hil.c -lm

clean:
	rm -rf $(BUILD)
