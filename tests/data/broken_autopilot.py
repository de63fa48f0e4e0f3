"""The Python autopilot with one clause of the wire contract broken on purpose, for the
conformance tests: `python broken_autopilot.py KIND AUTOPILOT-ARGS...`."""

from __future__ import annotations

import sys
from dataclasses import replace

import autopilot.guidance
import autopilot.node
from autopilot.cli import main

kind = sys.argv.pop(1)
node = autopilot.node.AutopilotNode
answer = node._answer

if kind == "answers-twice":
    def twice(self, state):
        answer(self, state)
        answer(self, state)
    node._answer = twice
elif kind == "no-clip":
    def unclipped(self, state):
        fs = self.full_scale_rad
        self.full_scale_rad = 1e9  # clips to a full scale of its own, then scales by the announced one
        try:
            answer(self, state)
        finally:
            self.full_scale_rad = fs
    node._answer = unclipped
elif kind == "guidance-at-once":
    add = autopilot.guidance.GuidanceSchedule.add
    autopilot.guidance.GuidanceSchedule.add = lambda self, g: add(self, replace(g, from_time_us=0))
elif kind == "binds-to-anyone":
    import protocols.mavlink_link

    init = protocols.mavlink_link.MavlinkLink.__init__

    def any_plant(self, *args, **kw):
        init(self, *args, **kw)
        self.binding.expect_address = None  # the first plant heartbeat from anywhere
    protocols.mavlink_link.MavlinkLink.__init__ = any_plant
elif kind == "accepts-duplicates":
    import protocols.mavlink_codec

    protocols.mavlink_codec.MavlinkCodec._check_sequence = lambda self, peer, seq: None
elif kind == "never-follows-a-restart":
    import protocols.e2e

    protocols.e2e.RESYNC_AFTER_REJECTIONS = 10**9  # a sender whose sequence starts again is refused
elif kind == "quits-on-restart":
    def quitting(self):
        if self._last_state is not None:
            self.request_stop("a plant restart")  # gives up instead of taking up the new run
    node._new_run = quitting
elif kind == "no-heartbeat":
    node._heartbeat = lambda self, now: None
elif kind == "answers-junk":
    # A unit it refuses makes it send its last command again: refused input moving a command.
    import protocols.link
    from protocols.messages import SwingCommand

    accept, send, last = protocols.link.Link._accept, protocols.link.Link.send, {}

    def sending(self, message):
        if isinstance(message, SwingCommand):
            last["command"] = message
        return send(self, message)

    def accepting(self, raw, rx_ns):
        before = self.counters.rejected_total
        accept(self, raw, rx_ns)
        if self.counters.rejected_total > before and "command" in last:
            send(self, last["command"])
    protocols.link.Link.send = sending
    protocols.link.Link._accept = accepting
elif kind == "never-signs":
    import protocols.config

    protocols.config.load_key = lambda path=None, env=None: None  # the key ignored: unsigned both ways
else:
    raise SystemExit(f"unknown break {kind!r}")

sys.exit(main())
