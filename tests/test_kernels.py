"""The model's kernels: compiled and interpreted agree, the compile cache never runs stale
code, and an unwritable cache only costs a compile (rig_support/jit.py)."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

numba = pytest.importorskip("numba")

from autopilot.attitude import AutopilotConfig  # noqa: E402
from autopilot.fuzzy import TABLE_I, FuzzyState, MembershipLayout, fuzzy_law, fuzzy_surface, surface_values  # noqa: E402
from autopilot.pd import PDState, pd_law  # noqa: E402
from plant_server.scenario import load_scenario  # noqa: E402
from plant_server.vehicle import coefficients_of, vehicle_rk4  # noqa: E402
from rig_support.jit import ENV_CACHE, ENV_JIT, compiled  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RNG = np.random.default_rng(20261217)


@compiled
def _pd_many(inputs: np.ndarray, out: np.ndarray) -> None:
    for i in range(inputs.shape[0]):
        r = inputs[i]
        u, (e, a, f) = pd_law(r[0], r[1], r[2], r[3] > 0.5, PDState(r[4], r[5], r[6]), r[7], r[8], r[9])
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = u, e, a, f


@compiled
def _fuzzy_many(inputs: np.ndarray, ec: np.ndarray, rc: np.ndarray, table: np.ndarray, out: np.ndarray) -> None:
    for i in range(inputs.shape[0]):
        r = inputs[i]
        u, (e,) = fuzzy_law(ec, rc, table, FuzzyState(r[0]), r[1], r[2], r[3])
        out[i, 0], out[i, 1] = u, e


@compiled
def _rk4_many(states: np.ndarray, u: np.ndarray, c: tuple, out: np.ndarray) -> None:
    z = (0.0, 0.0, 0.0)
    for i in range(states.shape[0]):
        s = states[i]
        x = (s[0], s[1], s[2], s[3], s[4], s[5])
        y = vehicle_rk4(x, (u[i, 0], u[i, 1], u[i, 2]), 1e-3, c, c, c, z, z, z, True, True)
        for j in range(6):
            out[i, j] = y[j]


def test_the_pd_law_compiled_is_the_interpreted_one_bit_for_bit():
    n = 2000
    inputs = np.column_stack([RNG.uniform(0, 10, n), RNG.uniform(0, 1, n), RNG.choice([0.0, 0.004], n),
                              RNG.integers(0, 2, n), *(RNG.normal(0, 1, (5, n))), RNG.choice([1e-3, 4e-3], n)])
    out = np.empty((n, 4))
    _pd_many(inputs, out)
    assert _pd_many.is_compiled
    expected = np.array([(u, *state) for u, state in (
        pd_law(r[0], r[1], r[2], r[3] > 0.5, PDState(r[4], r[5], r[6]), r[7], r[8], r[9]) for r in inputs)])
    assert np.array_equal(out, expected)


def test_the_fuzzy_surface_over_a_grid_compiled_is_the_interpreted_surface_bit_for_bit():
    # The margins' describing function asks surface_values for 300,000 points at once.
    lay = MembershipLayout.uniform(0.3, 12.0)
    e, de = RNG.normal(0, 0.3, 4000), RNG.normal(0, 12.0, 4000)
    out = np.empty(e.size)
    surface_values(lay.error_centers_rad, lay.error_rate_centers_rad_s, TABLE_I, e, de, out)
    assert surface_values.is_compiled
    assert np.array_equal(out, [fuzzy_surface(lay, TABLE_I, a, b) for a, b in zip(e, de)])


def test_the_fuzzy_law_compiled_is_the_interpreted_one_bit_for_bit():
    lay = MembershipLayout()
    n = 5000
    # errors and rates across the universe and beyond it (the clamped shoulders)
    inputs = np.column_stack([RNG.normal(0, 0.4, n), RNG.normal(0, 0.5, n), RNG.normal(0, 0.5, n),
                              RNG.choice([1e-3, 1e-2], n)])
    out = np.empty((n, 2))
    _fuzzy_many(inputs, np.array(lay.error_centers_rad), np.array(lay.error_rate_centers_rad_s),
                np.array(TABLE_I, dtype=float), out)
    expected = np.array([(u, *state) for u, state in (
        fuzzy_law(lay.error_centers_rad, lay.error_rate_centers_rad_s, TABLE_I, FuzzyState(r[0]), *r[1:])
        for r in inputs)])
    assert np.array_equal(out, expected)


def test_the_vehicle_kernel_compiled_agrees_with_the_interpreted_one_to_1e_12():
    """sin, cos and tan may differ in their last bits between numba's and CPython's libm
    calls; 1e-12 (relative to the state's scale) is the stated tolerance."""
    c = coefficients_of(load_scenario("paper-coupled").model)
    n = 2000
    states = np.column_stack([RNG.uniform(-1, 1, (n, 3)), RNG.uniform(-5, 5, (n, 3))])
    u = RNG.uniform(-0.3, 0.3, (n, 3))
    out = np.empty((n, 6))
    _rk4_many(states, u, c, out)
    z = (0.0, 0.0, 0.0)
    expected = np.array([vehicle_rk4(tuple(s), tuple(v), 1e-3, c, c, c, z, z, z, True, True)
                         for s, v in zip(states, u)])
    np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-12)


RUN_CASES = textwrap.dedent("""
    import json, sys
    from dataclasses import replace
    from autopilot.attitude import AutopilotConfig
    from hil.offline.batch import simulate_batch
    from hil.offline.simulate import simulate
    from plant_server.scenario import load_scenario
    s = replace(load_scenario("realistic-flight"), duration_s=0.4)
    cases = [replace(s, physics_substeps=2, command=replace(s.command, yaw_rad=0.1 * i)) for i in range(3)]
    out = {}
    for kind in ("pd", "fuzzy"):
        out[kind + ".batch"] = simulate_batch(cases, [AutopilotConfig(kind)] * 3).metrics
        out[kind + ".scalar"] = [simulate(c, AutopilotConfig(kind)).state[-1].tolist() for c in cases]
    json.dump(out, sys.stdout)
""")


def _run(code: str, cwd: Path, **env: str) -> subprocess.CompletedProcess:
    full = {**os.environ, "PYTHONPATH": str(cwd), **env}
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=full, capture_output=True, text=True,
                          timeout=300)


def _close(a, b, rel: float) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], rel) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y, rel) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=rel, abs_tol=1e-12)
    return a == b


def test_the_drivers_run_without_reference_counts_and_cannot_allocate():
    """Drivers are compiled with _nrt=False and the kernels inlined into them (docs/kernels.md):
    the plant's period, the lane loop and the step metrics have it, and a driver that
    allocates is refused."""
    from hil.offline.batch import simulate_batch
    from logs.step_metrics import step_metrics
    from plant_server.period import fly_period

    s = load_scenario("paper-coupled")
    simulate_batch([s], [AutopilotConfig("fuzzy")])
    s.plant()  # loads the period
    step_metrics([0.0, 1.0], [0.0, 1.0], 1.0)
    from hil.offline.lanes import fly_lanes
    from logs.step_metrics import _step_metric_numbers

    for driver in (fly_lanes, fly_period, _step_metric_numbers):
        assert driver.is_compiled and driver._impl.targetoptions.get("_nrt") is False, driver.__name__
    # and the kernels are inlined into them: the hook on numba's code library is in place
    from numba.core.codegen import CPUCodeLibrary

    assert "_inline_kernels" in CPUCodeLibrary.add_ir_module.__qualname__

    @compiled
    def allocates(n):
        return np.zeros(n).sum()

    with pytest.raises(numba.core.errors.TypingError):
        allocates(3)


def test_without_numba_everything_runs_interpreted_with_the_same_numbers(tmp_path):
    """LAUNCH_HIL_JIT=0 is what a machine without numba runs: the plant's period, the batch
    lanes and the controllers all interpreted. Same figures as compiled, to 1e-12."""
    interpreted = _run(RUN_CASES, ROOT, **{ENV_JIT: "0"})
    assert interpreted.returncode == 0, interpreted.stderr
    compiled_run = _run(RUN_CASES, ROOT, **{ENV_JIT: "1"})  # the user's cache: earlier tests filled it
    assert compiled_run.returncode == 0, compiled_run.stderr
    a, b = json.loads(interpreted.stdout), json.loads(compiled_run.stdout)
    assert _close(a, b, 1e-12)
    assert a["pd.batch"][0]["pitch.overshoot"] is not None


SCALAR_RUN = textwrap.dedent("""
    import json, sys
    from dataclasses import replace
    from autopilot.attitude import AutopilotConfig
    from hil.offline.simulate import simulate
    from plant_server.scenario import load_scenario
    s = replace(load_scenario("paper-coupled"), duration_s=0.4)
    json.dump([simulate(s, AutopilotConfig("pd")).state[-1].tolist() for _ in range(2)], sys.stdout)
""")


def test_an_unwritable_cache_compiles_in_memory_and_says_so_once(tmp_path):
    """A read-only home or checkout: the plant (here two runs in one process) still flies."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory\n")
    run = _run(SCALAR_RUN, ROOT, **{ENV_JIT: "1", ENV_CACHE: str(blocker / "cache")})
    assert run.returncode == 0, run.stderr
    assert run.stderr.count("compile in memory") == 1, run.stderr
    first, second = json.loads(run.stdout)
    interpreted = _run(SCALAR_RUN, ROOT, **{ENV_JIT: "0"})
    assert first == second and _close(first, json.loads(interpreted.stdout)[0], 1e-12)


EDITED = textwrap.dedent("""
    import json, sys
    from rig_support.jit import compiled
    from plant_server.vehicle import vehicle_rk4

    @compiled
    def fly(n):
        x = (0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
        z = (0.0, 0.0, 0.0)
        c = (40.0, 0.1, 48.0, 0.8, 91.0, 0.98, 0.0, 0.0, 0.0)
        for _ in range(n):
            x = vehicle_rk4(x, (0.01, 0.0, 0.0), 1e-3, c, c, c, z, z, z, True, True)
        return x[2]

    value = fly(100)
    hits = sum(fly._impl.stats.cache_hits.values()) if hasattr(fly._impl, "stats") else -1
    json.dump({"value": value, "hits": hits}, sys.stdout)
""")


def test_an_edit_to_a_kernel_in_another_file_is_picked_up_by_the_cache(tmp_path):
    """numba keys a cached function on its own file only; the cache directory is keyed on
    every kernel file, so editing vehicle.py recompiles a driver that lives elsewhere."""
    copy = tmp_path / "checkout"
    for package in ("rig_support", "plant_server", "autopilot", "hil", "logs", "protocols", "scenarios"):
        shutil.copytree(ROOT / package, copy / package, ignore=shutil.ignore_patterns("__pycache__"))
    (copy / "driver.py").write_text(EDITED)
    code = "import runpy; runpy.run_path('driver.py', run_name='__main__')"
    env = {ENV_JIT: "1", ENV_CACHE: str(tmp_path / "cache")}
    first = _run(code, copy, **env)
    assert first.returncode == 0, first.stderr
    again = _run(code, copy, **env)
    assert json.loads(again.stdout)["hits"] >= 1, "the second run should load the cached driver"
    assert json.loads(again.stdout)["value"] == json.loads(first.stdout)["value"]
    vehicle = copy / "plant_server" / "vehicle.py"
    source = vehicle.read_text()
    edit = "dwz = -a0 * theta - a1 * wz + b * d_theta + acc[2]"
    assert edit in source
    vehicle.write_text(source.replace(edit, "dwz = -a0 * theta - a1 * wz + 2.0 * b * d_theta + acc[2]"))
    edited = _run(code, copy, **env)
    assert edited.returncode == 0, edited.stderr
    interpreted = _run(code, copy, **{ENV_JIT: "0"})
    assert json.loads(edited.stdout)["value"] != json.loads(first.stdout)["value"]
    assert math.isclose(json.loads(edited.stdout)["value"], json.loads(interpreted.stdout)["value"], rel_tol=1e-12)


AUTOPILOT_ALONE = textwrap.dedent("""
    import json, sys
    sys.modules["numba"] = None  # as on a flight computer without it: any import of numba fails
    from autopilot.attitude import AttitudeAutopilot, AutopilotConfig
    import autopilot.cli, autopilot.node  # the whole deployable package
    out = {}
    for kind in ("pd", "fuzzy"):
        ap = AttitudeAutopilot(AutopilotConfig(kind))
        out[kind] = [ap((1.0, 0.2, -0.1), (0.01 * k, 0.002 * k, -0.001 * k), 1e-3) for k in range(50)]
    json.dump({"out": out, "plant_imported": any(m.startswith("plant_server") for m in sys.modules)}, sys.stdout)
""")


def test_the_autopilot_runs_without_numba_or_the_plant_with_the_same_commands(tmp_path):
    from autopilot.attitude import AttitudeAutopilot, AutopilotConfig

    run = _run(AUTOPILOT_ALONE, ROOT)
    assert run.returncode == 0, run.stderr
    doc = json.loads(run.stdout)
    assert not doc["plant_imported"]
    for kind in ("pd", "fuzzy"):
        ap = AttitudeAutopilot(AutopilotConfig(kind))
        here = [list(ap((1.0, 0.2, -0.1), (0.01 * k, 0.002 * k, -0.001 * k), 1e-3)) for k in range(50)]
        assert doc["out"][kind] == here  # bit for bit (JSON keeps a float's repr)


def test_every_file_with_a_kernel_is_in_the_cache_key():
    """KERNEL_FILES keys the compiled cache: a kernel file left out of it would be served stale after
    an edit (the bug the hash-keyed cache fixed), so every file that defines one must be listed."""
    import re

    from rig_support.jit import KERNEL_FILES, ROOT

    decorated = re.compile(r"^@(kernel|compiled)\b", re.M)
    found = set()
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith((".venv/", "tests/", "tools/", "out/", "examples/")):
            continue
        if decorated.search(path.read_text(encoding="utf-8")):
            found.add(rel)
    assert found, "no kernel found: the pattern is wrong"
    assert found <= set(KERNEL_FILES), f"kernels in files KERNEL_FILES leaves out: {sorted(found - set(KERNEL_FILES))}"


def test_the_kernels_servo_numbers_are_the_actuators_servo_kinds():
    from plant_server.actuator import SERVO_KINDS
    from plant_server.period import IDEAL, SECOND_ORDER

    assert [SERVO_KINDS.index(k) for k in ("ideal", "second_order")] == [IDEAL, SECOND_ORDER]


@compiled
def _sum_pair(x: tuple[float, float], a: np.ndarray) -> float:
    return x[0] + x[1] + a[0]


def test_a_specialised_driver_is_the_compiled_entry_for_exactly_those_types_or_the_driver():
    a = np.ones(3)
    assert _sum_pair((1.0, 2.0), a) == 4.0
    entry = _sum_pair.specialised((1.0, 2.0), a)
    assert entry is not _sum_pair and entry((0.5, 0.25), a) == 1.75
    assert _sum_pair.specialised((1, 2), a) is _sum_pair  # never compiled for ints: dispatched
    assert _sum_pair.specialised((1.0, 2.0, 3.0), a) is _sum_pair


def _realism_variants(scenario):
    from plant_server.actuator import ActuatorConfig
    from plant_server.sensors import SensorConfig

    limit = scenario.swing_limit_rad
    servos = {kind: ActuatorConfig(swing_limit_rad=limit, servo=kind, rate_limit_rad_s=0.5, dead_band_rad=1e-4,
                                   delay_periods=2) for kind in ("first_order", "second_order")}
    sensors = SensorConfig(enabled=True, seed=7, gyro_noise_density_rad_s_per_rthz=1e-4,
                           gyro_bias_walk_rad_s_per_rts=1e-5, attitude_noise_rad=1e-4, delay_periods=3)
    return {"as shipped": scenario, **{k: replace(scenario, actuator=a) for k, a in servos.items()},
            "sensors": replace(scenario, sensors=sensors)}


@pytest.mark.parametrize("name", ["paper-nominal", "paper-coupled", "realistic-flight", "flexible-flight"])
def test_a_plant_calls_its_period_compiled_entry_with_the_numbers_numba_dispatch_gives(name):
    from plant_server.period import fly_period

    for variant, scenario in _realism_variants(load_scenario(name)).items():
        fast, dispatched = scenario.plant(), scenario.plant()
        assert fast._period is not fly_period, f"{name} ({variant}): the plant's period is dispatched"
        dispatched._period = fly_period
        rng = np.random.default_rng(3)
        for k in range(300):
            command = tuple(float(v) for v in rng.normal(0.0, 0.02, 3))
            timed = ((0.0, command),) if k % 3 else ((0.4e-3, command), (0.7e-3, (0.0, 0.0, 0.0)))
            assert fast.step_timed(timed) == dispatched.step_timed(timed), f"{name} ({variant}), period {k}"
            assert (fast.applied, fast.limits_active) == (dispatched.applied, dispatched.limits_active)
        np.testing.assert_array_equal(fast.modal_state, dispatched.modal_state)
