"""Parameters a ground station can read and tune (autopilot/parameters.py, autopilot/gcs.py, the C
build's gcs.c): the table, the protocol against a hand-written client for both builds, and the
plant's read-only stream answering with the empty set."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from autopilot.attitude import AutopilotConfig
from autopilot.config import load_autopilot_config
from autopilot.parameters import NAME_MAX_CHARS, ParameterError, ParameterSet, params_text
from hil.rig.parameter_client import ParameterClient, float32

REPO = Path(__file__).resolve().parents[1]
CONFIGS = sorted((REPO / "autopilot" / "configs").glob("*.toml"))
pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_preset_has_protocol_names_and_gives_itself_back(path):
    config = load_autopilot_config(str(path), "pd")
    params = ParameterSet(config)
    assert len(set(params.names)) == len(params.names)
    assert all(0 < len(n) <= NAME_MAX_CHARS and n.isascii() for n in params.names)
    assert params.derived(params.values) == config
    # Each filter section's kind is there, read only.
    kinds = [n for n in params.names if n.endswith("_KIND")]
    assert len(kinds) == sum(len(config.filters.sections(c)) for c in range(3))


def test_a_change_gives_the_configuration_with_it_and_a_refusal_changes_nothing():
    config = load_autopilot_config(str(REPO / "autopilot" / "configs" / "pd-flexible-flight.toml"), "pd")
    params = ParameterSet(config)
    assert params.set("PD_KP", 6.5).pd_gains.kp == 6.5
    assert params.set("FP2_FREQ", 150.0).filters.pitch[1].frequency_rad_s == 150.0
    scaled = params.set("FZ_E_SCALE", 2.0).fuzzy_layout.error_centers_rad
    assert scaled == tuple(2.0 * c for c in config.fuzzy_layout.error_centers_rad)
    before = dict(params.values)
    for name, value, why in [("PD_KP", math.nan, "not a number"), ("PD_KP", -1.0, "outside"),
                             ("PD_ON_MEAS", 0.5, "0 or 1"), ("FP1_KIND", 2.0, "read only"),
                             ("NO_SUCH", 1.0, "no such parameter"), ("FZ_E3", 0.3, "strictly increasing"),
                             ("FP2_FREQ", 4000.0, "Nyquist")]:
        with pytest.raises(ParameterError, match=why):
            params.set(name, value, 1000.0)
        assert params.values == before


def gcs_autopilot(kind: str, c_autopilot: Path | None, gcs_port: int, plant_port: int,
                  tmp_path: Path, config: Path | None = None) -> tuple[subprocess.Popen, Path]:
    summary = tmp_path / f"{kind}.json"
    common = ["--gcs", f"udpin:127.0.0.1:{gcs_port}", "--mavlink", f"udpout:127.0.0.1:{plant_port}",
              "--max-runtime-s", "30", "--summary-json", str(summary), "--quiet"]
    if config is not None and kind == "c":
        params = tmp_path / "config.params"
        params.write_text(params_text(load_autopilot_config(str(config), "pd")), encoding="utf-8")
        common += ["--params", str(params)]
    elif config is not None:
        common += ["--config", str(config)]
    argv = [str(c_autopilot), *common] if kind == "c" else \
        [sys.executable, "-m", "autopilot.cli", "--transport", "mavlink", *common]
    return subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True), summary


def wait_for_list(client: ParameterClient, timeout_s: float = 20.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = client.fetch(0.3)
        if got:
            return got
    raise AssertionError("no PARAM_VALUE within the timeout")


@pytest.mark.parametrize("kind", ["python", "c"])
def test_both_builds_answer_the_parameter_protocol(kind, c_autopilot, free_udp_port, tmp_path):
    from hil.rig.processes import free_udp_port as another_port

    proc, summary = gcs_autopilot(kind, c_autopilot, free_udp_port, another_port(), tmp_path)
    client = ParameterClient("127.0.0.1", free_udp_port)
    try:
        listed = wait_for_list(client)
        expected = ParameterSet(AutopilotConfig())
        assert sorted(listed) == sorted(expected.names)
        assert {v[2] for v in listed.values()} == {len(expected.names)}  # param_count
        assert sorted(v[1] for v in listed.values()) == list(range(len(expected.names)))  # every index once
        assert listed["PD_KP"][0] == float32(5.84)
        assert client.read(index=listed["PD_KD"][1]) == [("PD_KD", float32(0.351), listed["PD_KD"][1])]
        assert client.read(name="FZ_DE6")[0][:2] == ("FZ_DE6", 20.0)
        assert client.set("PD_KP", 6.5) == 6.5  # echoed with the value in force
        assert client.set("PD_KD", -1.0) == float32(0.351)  # refused: echoed with the old one
        assert client.set("FP1_KIND", 1.0) is None  # no such parameter here: no answer
        assert client.read(name="NO_SUCH", timeout_s=0.3) == []
        assert client.fetch()["PD_KP"][0] == 6.5
    finally:
        client.close()
        proc.terminate()
        proc.wait(10)
    doc = json.loads(summary.read_text())
    sets, refused = doc["parameter_sets"], doc["parameter_sets_refused"]
    assert (sets, refused) == (1, 3)  # PD_KD out of range, FP1_KIND and NO_SUCH unknown


@pytest.mark.parametrize("kind", ["python", "c"])
def test_both_builds_refuse_the_filter_settings_the_python_table_refuses(kind, c_autopilot, free_udp_port, tmp_path):
    from hil.rig.processes import free_udp_port as another_port

    config = REPO / "autopilot" / "configs" / "pd-flexible-flight.toml"
    proc, _ = gcs_autopilot(kind, c_autopilot, free_udp_port, another_port(), tmp_path, config)
    client = ParameterClient("127.0.0.1", free_udp_port)
    try:
        wait_for_list(client)
        for name, value in (("FP2_FREQ", 0.0), ("FP2_WIDTH", 0.0), ("FP1_ZERO", 0.0), ("FP2_DEPTH", -1.0),
                            ("FP2_FREQ", 4000.0)):  # not positive, not >= 0, beyond Nyquist at 1 kHz
            old = {"FP2_FREQ": 140.0, "FP2_WIDTH": float32(0.2), "FP1_ZERO": 35.0, "FP2_DEPTH": 30.0}[name]
            assert client.set(name, value) == old, (name, value)
        assert client.set("FP2_FREQ", 150.0) == 150.0
    finally:
        client.close()
        proc.terminate()
        proc.wait(10)


def test_a_gcs_url_that_cannot_be_listened_on_is_one_line_and_exit_2(c_autopilot, free_udp_port):
    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    held.bind(("127.0.0.1", free_udp_port))
    try:
        for argv in ([sys.executable, "-m", "autopilot.cli"], [str(c_autopilot)]):
            for url in (f"udpin:127.0.0.1:{free_udp_port}", "tcp:nowhere"):
                p = subprocess.run([*argv, "--gcs", url, "--max-runtime-s", "5"], cwd=REPO, capture_output=True,
                                   text=True, timeout=30)
                assert p.returncode == 2 and len(p.stderr.strip().splitlines()) <= 2 and "--gcs" in p.stderr, \
                    (argv, url, p.stderr)
    finally:
        held.close()


def test_the_plant_stream_answers_a_parameter_list_with_the_empty_set(free_udp_port):
    from protocols.gcs_stream import GcsStream

    ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ground.bind(("127.0.0.1", free_udp_port))
    ground.settimeout(5.0)
    stream = GcsStream(f"udpout:127.0.0.1:{free_udp_port}")
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = mavlink2.MAVLink(None)
    try:
        stream.poll()  # its heartbeat: the stream's address
        _, stream_address = ground.recvfrom(65535)
        ground.sendto(mavlink2.MAVLink_param_request_list_message(1, 0).pack(mav), stream_address)
        deadline = time.monotonic() + 5.0
        values = []
        while not values and time.monotonic() < deadline:
            stream.poll()
            try:
                data, _ = ground.recvfrom(65535)
            except TimeoutError:
                break
            values = [m for m in parser.parse_buffer(data) or [] if m.get_type() == "PARAM_VALUE"]
        assert len(values) == 1 and values[0].param_count == 0 and values[0].param_index == 65535
    finally:
        stream.close()
        ground.close()
