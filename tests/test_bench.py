"""The benchmarks run and write their figures; their timings are never asserted."""

from __future__ import annotations

import json

import pytest

from hil.cli import main as hil_main


@pytest.mark.timeout(300)
def test_bench_quick_writes_report_json_and_histograms(tmp_path, capsys):
    assert hil_main(["bench", "--quick", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "latency p50" in out and "lockstep at 1 kHz" in out
    doc = json.loads((tmp_path / "results.json").read_text())
    assert [r["rate_hz"] for r in doc["realtime"] if r["transport"] == "mavlink" and not r["rt"]] == [250.0, 1000.0]
    if doc["rt_permitted"]:  # the same rows again with the real-time settings, in the same run
        assert [r["rate_hz"] for r in doc["realtime"] if r["rt"]] == [250.0, 1000.0]
        assert [ls["rt"] for ls in doc["lockstep"]] == [False, True]
    for r in doc["realtime"]:
        assert r["failed"] is None, r  # PD on the coupled case is stable at every rate
        assert r["floor_p50_us"] > 0 and r["latency_p50_us"] > 0 and 0 <= r["on_time_fraction"] <= 1
    assert (tmp_path / "report.md").read_text().startswith("# hil bench report")
    assert len(list(tmp_path.glob("latency-*.png"))) == len(doc["realtime"])


@pytest.mark.timeout(120)
def test_bench_codecs_and_sim_print_figures(capsys):
    assert hil_main(["bench", "codecs", "--n", "200"]) == 0
    assert hil_main(["bench", "sim", "--sim-seconds", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "mavlink" in out and "can" in out and "real time" in out


@pytest.mark.timeout(300)
def test_bench_placement_prints_every_placement(capsys):
    from protocols.process_tuning import rt_permitted

    assert hil_main(["bench", "placement", "--duration-s", "0.5", "--runs", "1"]) == 0
    out = capsys.readouterr().out
    if rt_permitted()[0]:
        from hil.bench_placement import PLACEMENTS

        rows = [line for line in out.splitlines() if line.startswith(tuple(PLACEMENTS))]
        assert len(rows) == len(PLACEMENTS) and all(row.rstrip().endswith(" 1") for row in rows)  # one run each
    else:
        assert "not permitted" in out
