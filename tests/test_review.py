"""hil review: metrics and loop figures from the MCAP alone, compared with known inputs."""

from __future__ import annotations

import json
from pathlib import Path

import control as ct
import numpy as np
import pytest
from mcap.writer import Writer

from hil.cli import main as hil_main
from hil.rig.review import EXIT_FOREIGN, EXIT_PARTIAL, EXIT_UNREADABLE
from logs.recorder import McapSink
from logs.recording import read_recording
from logs.schemas import MESSAGE_SCHEMAS
from protocols.link import WireRecord
from protocols.memory import encode_json
from protocols.messages import Guidance, SwingCommand, VehicleState

SCENARIO = {"name": "synthetic", "command": {"pitch_rad": 1.0, "yaw_rad": 0.5, "roll_rad": 0.0},
            "actuator": {"swing_limit_rad": 400.0}, "run": {"rate_hz": 1000.0, "duration_s": 3.0}}


def synthetic(path: Path, theta, psi, tx_ns, rx_ns, *, scenario=True, mode="realtime", guidance=(1.0, 0.5, 0.0),
              end=True):
    """A recording in the rig's format with exactly the given states and timings."""
    sink = McapSink(path, 0.5)
    meta = {"run": {"role": "plant-server", "mode": mode, "transport": "mavlink", "rate_hz": "1000.0",
                    "label.controller": "pd"}}
    if scenario:
        meta["scenario"] = {"json": json.dumps(SCENARIO), "name": "synthetic"}
    sink.handle(("meta", meta))

    def wire(direction, t, m):
        sink.wire(WireRecord(direction, int(t), "memory", (encode_json(m),), (m,)))

    if guidance is not None:
        wire("tx", tx_ns[0] - 1000, Guidance(*guidance))
    for k, (th, ps, tx, rx) in enumerate(zip(theta, psi, tx_ns, rx_ns)):
        wire("tx", tx, VehicleState(k, k * 1000, 0.0, float(ps), float(th), 0.0, 0.0, 0.0))
        if rx is not None:
            wire("rx", rx, SwingCommand(k, k * 1000, 1.0, 0.0, 0.0, 5, 0))
        sink.json("/plant/step", tx + 500_000, {"seq": k, "sim_time_us": k * 1000, "applied_rad": [1.0, 0.0, 0.0],
                                                "command_seq": k, "failsafe": False, "saturated": False,
                                                "late_ns": 0})
        if k % 1000 == 999:
            sink.flush()  # a chunk a simulated second, as the recorder cuts them
    if end:  # the plant's stop record, which a finished run has
        sink.json("/events", int(tx_ns[-1]) + 1_000_000, {"kind": "run_end", "detail": "completed",
                                                         "steps": len(theta), "planned_steps": len(theta)})
    sink.finish()
    return path


def review_json(capsys, *args) -> tuple[int, dict]:
    status = hil_main(["review", *map(str, args), "--json"])
    out = capsys.readouterr().out
    return status, (json.loads(out) if out.strip() else {})


@pytest.fixture
def known(tmp_path):
    """Responses of known systems, periods of 1 ms with known jitter, known per-sample delays."""
    n = 3001
    t = np.arange(n) * 1e-3
    _, theta = ct.step_response(ct.tf([25], [1, 3, 25]), t)
    _, psi = ct.step_response(ct.tf([2], [1, 3, 2]), t)
    rng = np.random.default_rng(7)
    jitter_ns = rng.integers(-20_000, 20_000, n)
    tx = 10**12 + np.arange(n) * 1_000_000 + jitter_ns
    delay_ns = rng.integers(50_000, 400_000, n)
    path = synthetic(tmp_path / "known.mcap", theta, 0.5 * np.asarray(psi), tx, tx + delay_ns)
    return path, t, np.asarray(theta), 0.5 * np.asarray(psi), tx, delay_ns


def test_step_metrics_equal_python_control_step_info(known, capsys):
    path, t, theta, psi, _, _ = known
    status, doc = review_json(capsys, path)
    assert status == 0 and doc["warnings"] == []
    pitch, yaw = doc["results"]["pd"]["pitch"], doc["results"]["pd"]["yaw"]
    for metrics, y, cmd in ((pitch, theta, 1.0), (yaw, psi, 0.5)):
        info = ct.step_info(y / cmd, t)
        assert metrics["rise_time_s"] == pytest.approx(info["RiseTime"], abs=1e-9)
        assert metrics["settling_time_s"] == pytest.approx(info["SettlingTime"], abs=1e-9)
        assert metrics["peak_time_s"] == pytest.approx(info["PeakTime"], abs=1e-9)
        assert 100 * metrics["overshoot_rel_final"] == pytest.approx(info["Overshoot"], rel=1e-9, abs=1e-9)
    assert all(v is None for v in doc["results"]["pd"]["roll"].values())


def test_latency_and_jitter_equal_the_known_delays_and_periods(known, capsys):
    path, _, _, _, tx, delay_ns = known
    _, doc = review_json(capsys, path)
    lat = doc["loop"]["latency"]
    assert lat["samples"] == len(delay_ns)
    for key, q in (("p50_us", 50), ("p95_us", 95), ("p99_us", 99), ("max_us", 100)):
        assert lat[key] == pytest.approx(np.percentile(delay_ns, q) / 1e3, rel=1e-12)
    period = doc["loop"]["stream_periods"]["VehicleState (tx)"]
    expected = np.diff(np.sort(tx)).astype(float)
    assert period["mean_us"] == pytest.approx(expected.mean() / 1e3, rel=1e-12)
    assert period["nominal_us"] == 1000.0  # realtime at 1 kHz: jitter against the nominal period
    assert period["jitter_p99_us"] == pytest.approx(np.percentile(np.abs(expected - 1e6), 99) / 1e3, rel=1e-12)
    assert doc["loop"]["states_sent"] == doc["loop"]["states_answered"] == 3001


def test_lost_and_duplicated_commands_are_counted(tmp_path, capsys):
    n = 200
    tx = 10**9 + np.arange(n) * 1_000_000
    rx = [None if k % 10 == 3 else int(t + 100_000) for k, t in enumerate(tx)]
    path = synthetic(tmp_path / "lossy.mcap", np.ones(n), np.zeros(n), tx, rx)
    _, doc = review_json(capsys, path)
    assert doc["loop"]["unanswered_states"] == 20 and doc["loop"]["latency"]["samples"] == 180


def test_compare_deltas_equal_the_difference_of_two_reviews(known, tmp_path, capsys):
    path_a = known[0]
    n = 1001
    tx = 10**12 + np.arange(n) * 1_000_000
    path_b = synthetic(tmp_path / "b.mcap", np.linspace(0, 0.9, n), np.linspace(0, 0.4, n), tx, tx + 77_000)
    _, a = review_json(capsys, path_a)
    _, b = review_json(capsys, path_b)
    status, both = review_json(capsys, path_a, "--compare", path_b)
    assert status == 0
    delta = both["compare"]["delta"]
    for ch in ("pitch", "yaw"):
        for name, va in a["results"]["pd"][ch].items():
            vb = b["results"]["pd"][ch][name]
            if va is not None and vb is not None:
                assert delta["results"][ch][name] == pytest.approx(vb - va, abs=1e-12)
    for key in ("p50_us", "p99_us", "max_us"):
        assert delta["loop"]["latency"][key] == pytest.approx(b["loop"]["latency"][key] - a["loop"]["latency"][key])
    assert both["compare"]["other"]["results"] == b["results"]


def test_plots_are_written(known, tmp_path, capsys):
    out = tmp_path / "plots"
    assert hil_main(["review", str(known[0]), "--plots", str(out)]) == 0
    names = sorted(p.name for p in out.glob("*.png"))
    assert names == ["attitude.png", "latency_histogram.png", "period_jitter.png", "swing.png"]
    assert all(p.stat().st_size > 20_000 and p.read_bytes()[:4] == b"\x89PNG" for p in out.glob("*.png"))


def test_offline_recording_reviews_to_the_simulate_numbers(tmp_path, capsys):
    out = tmp_path / "offline.mcap"
    assert hil_main(["simulate", "--scenario", "paper-coupled", "--controller", "fuzzy", "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert hil_main(["simulate", "--scenario", "paper-coupled", "--controller", "fuzzy", "--out", str(out)]) == 0
    capsys.readouterr()
    status, doc = review_json(capsys, out)
    assert status == 0
    for ch, metrics in sim["results"]["fuzzy"].items():  # the same numbers, from the file alone
        for name, value in metrics.items():
            got = doc["results"]["fuzzy"][ch][name]
            assert got == value if value is None else got == pytest.approx(value, abs=1e-12), (ch, name)
    assert doc["loop"]["latency"]["max_us"] == 0.0  # an offline loop has no latency


def test_truncated_recording_gives_partial_results(known, tmp_path, capsys):
    data = known[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])  # through the middle of the data, no summary
    status, doc = review_json(capsys, cut)
    assert status == EXIT_PARTIAL
    assert any("cut short" in w for w in doc["warnings"])
    assert doc["recording"]["complete"] is False


def test_truncated_mid_chunk_keeps_the_chunks_before(tmp_path, capsys, free_udp_port):
    from hil.rig.rehearse import Rehearsal, run_rehearsal

    rec = tmp_path / "run.mcap"
    # Realtime, so the run lasts its 2.5 s of wall time whatever the machine (a chunk a second):
    # a lockstep run on a fast idle machine ended inside its first chunk.
    run_rehearsal(Rehearsal("paper-nominal", "mavlink", "realtime", "pd", str(rec), free_udp_port,
                            duration_s=2.5, quiet=True))
    from mcap.reader import make_reader

    with rec.open("rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 3  # the countdown's second, then the flight's
    third = chunks[2]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(rec.read_bytes()[: third.chunk_start_offset + third.chunk_length // 2])
    status, doc = review_json(capsys, cut)
    assert status == EXIT_PARTIAL and doc["loop"]["latency"]["samples"] > 0
    assert doc["loop"]["states_sent"] < 2501


@pytest.mark.parametrize(("content", "status", "message"), [
    (b"", EXIT_UNREADABLE, "is empty"),
    (b"this is not an mcap file at all", EXIT_UNREADABLE, "is not an MCAP file"),
])
def test_unreadable_files(tmp_path, capsys, content, status, message):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    assert hil_main(["review", str(path)]) == status
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_missing_file(tmp_path, capsys):
    assert hil_main(["review", str(tmp_path / "none.mcap")]) == EXIT_UNREADABLE
    assert "cannot open" in capsys.readouterr().err


def test_mcap_from_another_tool(tmp_path, capsys):
    path = tmp_path / "other.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/camera/image", "raw", 0)
        for i in range(10):
            w.add_message(cid, i, b"pixels", i)
        w.finish()
    assert hil_main(["review", str(path)]) == EXIT_FOREIGN
    err = capsys.readouterr().err
    assert "no launch-hil topics" in err and "/camera/image" in err


def test_recording_without_scenario_metadata(tmp_path, capsys):
    n = 500
    tx = 10**9 + np.arange(n) * 1_000_000
    path = synthetic(tmp_path / "nometa.mcap", np.ones(n), np.zeros(n), tx, tx + 1000, scenario=False)
    status, doc = review_json(capsys, path)
    assert status == EXIT_PARTIAL
    assert any("no scenario metadata" in w for w in doc["warnings"])
    assert doc["results"]["pd"]["pitch"]["sse"] == pytest.approx(0.0)  # reference from the recorded guidance


def test_human_output_is_tables(known, capsys):
    assert hil_main(["review", str(known[0])]) == 0
    out = capsys.readouterr().out
    assert "loop latency [us]" in out and "pitch" in out and "events: none" in out


def test_a_malformed_document_is_a_counted_rejection_and_reading_goes_on(tmp_path, capsys):
    """Inside a valid chunk: one state that is not JSON, one that lacks a field, one with a
    string where a number belongs. Each is skipped and counted; every other sample is read."""
    n = 200
    path = tmp_path / "bad.mcap"
    sink = McapSink(path, 0.5)
    sink.handle(("meta", {"run": {"role": "plant-server", "rate_hz": "1000.0", "label.controller": "pd"},
                          "scenario": {"json": json.dumps(SCENARIO), "name": "synthetic"}}))
    sink.wire(WireRecord("tx", 1, "memory", (b"{}",), (Guidance(1.0, 0.0, 0.0),)))
    cid = sink._channel("/tx/VehicleState", "json", "VehicleState", MESSAGE_SCHEMAS["VehicleState"])
    good = dict(seq=0, sim_time_us=0, phi_rad=0.0, psi_rad=0.0, theta_rad=0.5, w_x_rad_s=0.0, w_y_rad_s=0.0,
                w_z_rad_s=0.0, flags=0)
    bad = {50: b"{not json", 51: json.dumps({k: v for k, v in good.items() if k != "theta_rad"}).encode(),
           52: json.dumps({**good, "theta_rad": "x"}).encode()}
    for k in range(n):
        sink._add(cid, 10**9 + k * 10**6, bad.get(k, json.dumps({**good, "seq": k, "sim_time_us": k * 1000}).encode()))
    sink.json("/events", 10**9, {"no_kind": 1})
    sink.json("/events", 10**9 + n * 10**6, {"kind": "run_end", "detail": "completed"})
    sink.finish()
    status, doc = review_json(capsys, path)
    assert status == EXIT_PARTIAL
    run = read_recording(path)
    assert run.complete and len(run.states["seq"]) == n - 3 and len(run.states["tx_ns"]) == n - 3
    assert sorted(set(range(n)) - set(run.states["seq"].tolist())) == [50, 51, 52]
    assert run.rejected_records == {"/tx/VehicleState": 3, "/events": 1}
    assert any("3 malformed messages on /tx/VehicleState" in w for w in doc["warnings"])
    assert not any("chunk" in w for w in doc["warnings"])


def test_a_plant_recording_without_its_stop_record_reviews_as_partial(tmp_path, capsys):
    t = np.arange(100) * 1e-3
    tx = 10**12 + np.arange(100) * 1_000_000
    path = synthetic(tmp_path / "killed.mcap", np.ones_like(t), np.zeros_like(t), tx, tx + 1000, end=False)
    status, doc = review_json(capsys, path)
    assert status == EXIT_PARTIAL and any("ended early" in w for w in doc["warnings"])
