"""Scenarios, the sweep engine (parallel, resumable, Dask), the benchmark and the envelope."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from studies.benchmark import KPI_KEYS, benchmark_case, run_benchmark
from studies.envelope import parse_range, run_envelope
from studies.scenarios import (ScenarioError, load_scenario, load_strategies, scenario_library,
                               strategy_library)
from studies.sweep import SweepCase, load_results, run_sweep

SHORT = """
name = "short-severe"
description = "a short severe start-up, torsion only"
duration = 12.0
wob = 220e3
rpm = 120.0
coupling = "none"
[[events]]
t = 6.0
set = { b0 = 0.03107 }
"""


@pytest.fixture()
def short_scenario(tmp_path):
    path = tmp_path / "short.toml"
    path.write_text(SHORT)
    return load_scenario(path)


# ------------------------------------------------------------------------------------------------
# Scenario files
# ------------------------------------------------------------------------------------------------
def test_shipped_library_loads_and_covers_the_issue():
    lib = scenario_library()
    assert {"startup-severe", "wob-step", "formation-change", "setpoint-change", "off-bottom", "noisy-sensors",
            "telemetry-delay", "startup-severe-two-way", "startup-severe-n10", "sensor-dropout"} <= set(lib)
    assert lib["sensor-dropout"].faults[0].kind == "hold" and lib["sensor-dropout"].faults[1].value == 20e3
    assert lib["wob-step"].wob == 160e3 and lib["wob-step"].events[0].changes == {"wob": 260e3}
    assert lib["formation-change"].events[0].changes["b0"] == pytest.approx(1.3 * 0.0239, rel=1e-3)
    sp = lib["setpoint-change"].speed_setpoint()
    assert sp(39.99) == pytest.approx(12.566, rel=1e-4) and sp(40.0) == pytest.approx(6.2832, rel=1e-4)
    assert lib["startup-severe-two-way"].coupling == "two-way" and lib["startup-severe-n10"].string_elements == 10
    assert {"open-loop", "oscillator-only", "softspeed", "ztorque", "lmpc"} <= set(strategy_library())


@pytest.mark.parametrize("text, fragment", [
    ('name = "x"\nduration = 10.0\nwob = 1e5\nrpm = 100\nwobb = 3', "unknown key 'wobb'"),
    ('name = "x"\nduration = 10.0\nwob = 1e5\nrpm = 100\nspeed = 3', "exactly one of 'rpm'"),
    ('name = "x"\nduration = -1.0\nwob = 1e5\nrpm = 100', "'duration' = -1.0: must be > 0"),
    ('name = "x"\nduration = 10.0\nwob = 220\nrpm = 100', "kN typed? did you mean wob = 220e3"),
    ('name = "x"\nduration = 10.0\nwob = 1e5\nspeed = 120', "rpm typed? did you mean rpm = 120"),
    ('name = "x"\nduration = 10.0\nwob = 1e5\nrpm = 100\ncoupling = "three-way"', "'coupling' = 'three-way'"),
    ('name = "x"\nduration = 10.0\nwob = 1e5\nrpm = 100\n[parameters]\nb7 = 1.0', "unknown parameter 'b7'"),
    ('name = "x"\nduration = 10.0\nwob = 1e5\nrpm = 100\n[rig]\nspeed_noise = -1.0', "speed_noise"),
    ('name = "x"\nduration = 10.0\nwob = 1e5\nrpm = 100\n[[events]]\nt = 20.0\nset = { wob = 1e5 }', "'events[0].t'"),
    ('name = "x"\nduration = 10.0\nwob = 1e5\nrpm = 100\n[[events]]\nt = 2.0\nset = { wob = 5e6 }', "buckles"),
    ('name = "x"\nduration = 10.0\nwob = 1e5\nrpm = 100\n[[setpoint]]\nt = 2.0', "'setpoint[0]'"),
    ('name = "x"\nduration = "ten"\nwob = 1e5\nrpm = 100', "expected a number"),
    ('name = "x" duration', "not valid TOML"),
    ('name = "x"\nduration = 10.0\nwob = 1e5\nrpm = 100\n[[faults]]\nsignal = "bit"\nt_start = 1.0\nt_end = 2.0',
     "fault signal 'bit'"),
    ('name = "x"\nduration = 10.0\nwob = 1e5\nrpm = 100\n[[faults]]\nsignal = "surface_torque"\nt_start = 3.0\n'
     't_end = 2.0', "need 0 <= t_start < t_end"),
])
def test_bad_scenario_files_are_refused_with_file_key_and_reason(tmp_path, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert str(path) in str(err.value) and fragment in str(err.value)


def test_bad_strategy_file(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[strategy.mine]\ncontroller = "pid"\n')
    with pytest.raises(ScenarioError, match="known controllers"):
        load_strategies(path)
    path.write_text('[strategy.mine]\ncontroller = "softspeed"\nflow_lps = 0.03\ncolour = 3\n')
    with pytest.raises(ScenarioError, match="unknown key 'colour'"):
        load_strategies(path)


# ------------------------------------------------------------------------------------------------
# The sweep engine
# ------------------------------------------------------------------------------------------------
def _square(x):
    if x == 3:
        raise RuntimeError("case three fails")
    return {"value": x * x}


def test_sweep_runs_in_parallel_records_failures_and_resumes(tmp_path):
    cases = [SweepCase(f"c{i}", {"i": i}, i) for i in range(6)]
    rep = run_sweep(cases, _square, tmp_path, workers=2, progress=False)
    assert rep.ran == 6 and rep.failed == 1 and rep.skipped == 0
    assert rep.results["c4"]["value"] == 16 and rep.results["c3"]["status"] == "failed"
    assert "case three fails" in rep.results["c3"]["error"]
    assert not list((tmp_path / "cases").glob(".*tmp"))          # atomic writes leave no temporaries
    (tmp_path / "cases" / "c5.json").unlink()
    (tmp_path / "cases" / "c2.json").write_text('{"status": "compl')   # a damaged file is run again
    rep = run_sweep(cases, _square, tmp_path, workers=2, progress=False)
    # c5 (deleted), c2 (damaged) and c3 (it raised: a crash is not a result) run again
    assert rep.ran == 3 and rep.skipped == 3 and rep.failed == 1
    assert load_results(tmp_path)["c5"]["value"] == 25
    with pytest.raises(ValueError, match="unique"):
        run_sweep([SweepCase("a", {}, 1), SweepCase("a", {}, 2)], _square, tmp_path, progress=False)


def test_a_killed_sweep_loses_at_most_the_cases_in_flight(tmp_path):
    """kill -9 in the middle of a sweep: the finished cases stay on disk and are skipped on the re-run."""
    module = tmp_path / "slowcases.py"
    module.write_text(textwrap.dedent("""
        import time
        def slow(x):
            time.sleep(0.4)
            return {"value": x}
    """))
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(tmp_path)!r})
        from slowcases import slow
        from studies.sweep import SweepCase, run_sweep
        run_sweep([SweepCase(f"k{{i}}", {{}}, i) for i in range(12)], slow, {str(tmp_path / 'out')!r}, workers=2,
                  progress=False)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).parent.parent,
                            start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline and len(list((tmp_path / "out" / "cases").glob("k*.json"))) < 4:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = {p.stem for p in (tmp_path / "out" / "cases").glob("k*.json")}
    assert 4 <= len(done) < 12
    for p in (tmp_path / "out" / "cases").glob("k*.json"):
        json.loads(p.read_text())                                # every file on disk is complete
    sys.path.insert(0, str(tmp_path))
    try:
        from slowcases import slow
        rep = run_sweep([SweepCase(f"k{i}", {}, i) for i in range(12)], slow, tmp_path / "out", workers=2,
                        progress=False)
    finally:
        sys.path.remove(str(tmp_path))
    assert rep.skipped == len(done) and rep.ran == 12 - len(done)


def test_same_seed_same_numbers_serial_pool_and_dask(tmp_path, short_scenario):
    """Real closed-loop cases: the serial run, the process pool and a local Dask cluster of 2 workers give
    bitwise-identical KPIs (same seed, same numbers)."""
    distributed = pytest.importorskip("distributed")
    strategies = load_strategies()
    cases = [SweepCase(name, {"strategy": name}, (short_scenario, strategies[name])) for name in ("open-loop", "softspeed")]
    serial = run_sweep(cases, benchmark_case, tmp_path / "serial", workers=1, progress=False)
    pool = run_sweep(cases, benchmark_case, tmp_path / "pool", workers=2, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        dask = run_sweep(cases, benchmark_case, tmp_path / "dask", scheduler=cl.scheduler_address, progress=False)
    for name in ("open-loop", "softspeed"):
        a, b, c = serial.results[name]["kpis"], pool.results[name]["kpis"], dask.results[name]["kpis"]
        for key in ("ssi", "mean_bit_speed", "peak_surface_torque", "top_drive_energy_J"):
            assert a[key] == b[key] == c[key]
        assert serial.results[name]["trace"]["bit_speed"] == dask.results[name]["trace"]["bit_speed"]


# ------------------------------------------------------------------------------------------------
# Benchmark and envelope
# ------------------------------------------------------------------------------------------------
def test_benchmark_report_files_and_dataset(tmp_path, short_scenario):
    import scipy.io
    import xarray as xr
    strategies = [load_strategies()[n] for n in ("open-loop", "softspeed")]
    report = run_benchmark([short_scenario], strategies, tmp_path, workers=2, progress=False)
    for name in ("benchmark.md", "benchmark.json", "benchmark.csv", "benchmark.nc", "kpi_heatmap.png",
                 "traces_short-severe.png"):
        assert (tmp_path / name).stat().st_size > 0
    md = (tmp_path / "benchmark.md").read_text()
    assert md.startswith("# Benchmark: oscillator-only against controller-assisted") and "## Headline" in md
    # one machine for every strategy, listed beside the results
    assert "The same drive and pumps for every strategy: motor torque within 60 kN m" in md
    assert report["limits"]["short-severe"]["torque_rate_limit_Nm_per_s"] == 200e3
    ds = xr.open_dataset(tmp_path / "benchmark.nc", engine="scipy")
    assert set(KPI_KEYS) <= set(ds.data_vars) and list(ds.strategy.values) == ["open-loop", "softspeed"]
    ssi = report["kpis"]["short-severe"]["softspeed"]["ssi"]
    assert float(ds["ssi"].sel(scenario="short-severe", strategy="softspeed")) == pytest.approx(ssi, rel=1e-12)
    # readable without xarray or the toolbox
    with scipy.io.netcdf_file(tmp_path / "benchmark.nc", "r", mmap=False) as f:
        assert f.variables["ssi"].shape == (1, 2)
    # the failure list names a reason for every strategy that is not free
    for f in report["failures"]:
        assert f["reason"]


def test_envelope_small_grid(tmp_path):
    import xarray as xr
    strategies = [load_strategies()["softspeed"]]
    rep = run_envelope(strategies, tmp_path, wob_range=(100e3, 300e3, 2), rpm_range=(60.0, 160.0, 2), duration=40.0,
                       coupling="none",
                       workers=2, progress=False)
    grid = np.array(rep["ssi"]["softspeed"])
    assert grid.shape == (2, 2) and np.all(np.isfinite(grid))
    # 100 kN at 160 rpm is free (SSI ~ 0); 300 kN at 60 rpm keeps stick-slip (the SoftSpeed-like PI fails there)
    assert grid[0, 1] < 0.2 and grid[1, 0] > 0.2
    assert rep["free_share"]["softspeed"] == pytest.approx(np.mean(grid < 0.2))
    ds = xr.open_dataset(tmp_path / "envelope.nc", engine="scipy")
    assert ds["ssi"].shape == (1, 2, 2)
    assert (tmp_path / "envelope_softspeed.png").stat().st_size > 0
    # every point that is not free says why, measured
    not_free = rep["not_free"]["softspeed"]
    assert [300e3, 60.0] in [p[:2] for p in not_free] and len(not_free) == int(np.sum(~(grid < 0.2)))
    assert all("stick-slip remains (SSI" in p[2] for p in not_free)
    # from an off-bottom start (rotate off bottom, tag, WOB ramp to 100 kN: 45 s), then 20 s on bottom
    off = run_envelope(strategies, tmp_path / "off", wob_range=(100e3, 100e3, 1), rpm_range=(160.0, 160.0, 1),
                       duration=20.0, start="off-bottom", workers=1, progress=False, figures=False)
    assert off["start"] == "off-bottom" and off["ssi"]["softspeed"][0][0] < 0.2


def test_range_flags():
    assert parse_range("50e3:300e3:6", "wob-range", "N", 0, 1.2e6) == (50e3, 300e3, 6)
    with pytest.raises(ValueError, match="did you mean kN"):
        parse_range("50:300:6", "wob-range", "N", 1000, 1.2e6)
    with pytest.raises(ValueError, match="MIN:MAX:N"):
        parse_range("50-300", "rpm-range", "rpm", 1, 240)


def test_benchmark_cli_json(cli, tmp_path):
    path = tmp_path / "short.toml"
    path.write_text(SHORT)
    code, out, err = cli("benchmark", "--scenarios", str(path), "--strategies", "open-loop", "--out",
                         str(tmp_path / "b"), "--json", "--workers", "1")
    assert code == 0, err
    data = json.loads(out)
    assert data["headline"][0]["scenario"] == "short-severe"
    assert set(data["kpis"]["short-severe"]["open-loop"]) == set(KPI_KEYS)
    code, _, err = cli("benchmark", "--scenarios", "no-such-scenario")
    assert code == 2 and "unknown scenario" in err
    code, _, err = cli("envelope", "--wob-range", "50:300:3")
    assert code == 2 and "did you mean kN" in err


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie (an orphan's zombie waits for a reaper that may not come)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_exit_when_the_sweep_is_killed(tmp_path):
    """kill -9 of the sweep's process alone (not its group): no worker of it is alive a few seconds later."""
    module = tmp_path / "sleepcases.py"
    module.write_text(textwrap.dedent("""
        import os, time
        def sleepy(payload):
            out, i = payload
            with open(os.path.join(out, f"pid{i}-{os.getpid()}"), "w"):
                pass
            time.sleep(60)          # a case far longer than the test: the worker is busy when its parent dies
            return {"value": i}
    """))
    pids_dir = tmp_path / "pids"
    pids_dir.mkdir()
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(tmp_path)!r})
        from sleepcases import sleepy
        from studies.sweep import SweepCase, run_sweep
        run_sweep([SweepCase(f"s{{i}}", {{}}, ({str(pids_dir)!r}, i)) for i in range(4)], sleepy,
                  {str(tmp_path / 'out')!r}, workers=2, progress=False)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).parent.parent)
    deadline = time.time() + 60
    while time.time() < deadline and len(list(pids_dir.iterdir())) < 2:
        time.sleep(0.05)
    workers = {int(p.name.split("-")[1]) for p in pids_dir.iterdir()}
    assert len(workers) == 2 and all(_alive(w) for w in workers)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 5.0
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.05)
    left = [w for w in workers if _alive(w)]
    for w in left:                                   # leave nothing behind, even when the test fails
        os.kill(w, signal.SIGKILL)
    assert not left, f"workers {left} outlived their killed parent"
