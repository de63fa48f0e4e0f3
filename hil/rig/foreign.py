"""Another team's autopilot as a process: its command line and its start, for `hil replay` and
`hil conformance`.

The build is a command line. `{url}` or `{port}` in it are replaced by where the rig's plant
listens; without either, the Python autopilot's own flags are appended
(`--transport mavlink --mavlink udpout:127.0.0.1:PORT`). It runs unsigned (HIL_MAVLINK_KEY
removed from its environment) unless the caller says otherwise, with its output in a file, not
a pipe: a build that logs every state would fill a pipe and stall.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import tempfile
from dataclasses import dataclass
from typing import IO


class ForeignStartError(ValueError):
    """The build's command does not start (one line)."""


def autopilot_argv(command: str, url: str, link_args: list[str] | None = None) -> list[str]:
    """The build's argv: {url} / {port} replaced, else `link_args` appended (default: the MAVLink
    flags for `url`; a CAN rehearsal gives its --transport can flags)."""
    if "{url}" in command or "{port}" in command:
        return shlex.split(command.replace("{url}", url).replace("{port}", url.rsplit(":", 1)[1]))
    return [*shlex.split(command), *(link_args if link_args is not None else ["--transport", "mavlink", "--mavlink",
                                                                              url])]


@dataclass
class ForeignAutopilot:
    process: subprocess.Popen
    output: IO[str]

    def last_words(self) -> str:
        """The last line it printed (for a message about why it stopped)."""
        self.output.seek(0)
        lines = self.output.read().strip().splitlines()
        return lines[-1] if lines else ""

    def stop(self, timeout_s: float = 5.0) -> int:
        try:
            return self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait(5.0)
        finally:
            self.output.close()


def start_autopilot(command: str, port: int, env: dict[str, str] | None = None,
                    link_args: list[str] | None = None) -> ForeignAutopilot:
    """The build, sent to the rig's plant on 127.0.0.1:`port` (MAVLink) or given `link_args` (CAN)."""
    argv = autopilot_argv(command, f"udpout:127.0.0.1:{port}", link_args)
    if env is None:
        env = {k: v for k, v in os.environ.items() if k != "HIL_MAVLINK_KEY"}
    output = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 - closed by stop()
    try:
        proc = subprocess.Popen(argv, env=env, stdout=output, stderr=subprocess.STDOUT, text=True)
    except OSError as exc:
        output.close()
        raise ForeignStartError(f"the autopilot command does not start: {argv[0]}: {exc.strerror}") from None
    return ForeignAutopilot(proc, output)
