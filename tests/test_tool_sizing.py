"""Tool sizing (studies/tool_sizing.py): the bigger tool's scaling law, the slow bit speed, the search, a tiny
real sweep through the engine, and the command line's bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from studies.tool_sizing import (CONTROLLERS, collar_inertia_per_metre, parse_points, pump_limited_scale,
                                 search_smallest, sized_bit_inertia, sized_tool, slow_bit_speed, steepest_fall,
                                 tool_figures)
from toolbox.oscillator import flow_split_fraction, seed000
from toolbox.parameters import seed001
from toolbox.rig import PumpParameters


# ------------------------------------------------------------------------------------------------
# The bigger tool
# ------------------------------------------------------------------------------------------------
def _closure(g, k: float, q: float) -> dict:
    """The closure of docs/oscillator.md written out for a tool whose inertias are k times the paper's."""
    j1, j2, j3 = k * g.fork_inertia, k * g.hammer_inertia, k * g.valve_inertia
    r1, r2, r3 = g.fork_inner_radius, g.hammer_inner_radius, g.hammer_outer_radius
    fh = flow_split_fraction(g.centre_tube_orifice_pitch, g.centre_tube_inner_diameter,
                             g.split_friction_coefficient, g.split_diameter_coefficient)
    ff = flow_split_fraction(g.upper_joint_orifice_pitch, g.upper_joint_inner_diameter,
                             g.split_friction_coefficient, g.split_diameter_coefficient)
    s_h, s_f = g.hammer_length * (r3 ** 2 - r2 ** 2), g.fork_length * (r2 ** 2 - r1 ** 2)
    t1, t2 = g.hammer_stroke * s_h / (fh * q), g.fork_stroke * s_f / (ff * q)
    w11, wr2 = 2 * g.hammer_stroke / t1, 2 * g.fork_stroke / t2
    jm, jn = (j1 + j2) * j3 / (j1 + j2 + j3), j1 * (j2 + j3) / (j1 + j2 + j3)
    p4 = 2 * g.hammer_stroke * (j1 + j2) / (s_h * t1 ** 2)
    p5 = 2 * g.fork_stroke * j1 / (s_f * t2 ** 2)
    return {"period": 2 * (t1 + t2), "H1": jm * w11, "H2": jn * wr2, "dp": (p4 * t1 + p5 * t2) / (t1 + t2)}


@pytest.mark.parametrize("k", [1.0, 7.5, 300.0, 1000.0])
@pytest.mark.parametrize("q", [0.020, 0.030, 0.040])
def test_bigger_tool_impulse_and_pressure_drop_follow_the_closure(k, q):
    """Inertias x k: impulses and pressure drop x k (the closure's formulas, rel 1e-12), period unchanged,
    Hertz pulse widths x k^0.4 and peaks x k^0.6 (rel 1e-9)."""
    g = seed000()
    ref = _closure(g, k, q)
    c, c1 = sized_tool(k).cycle(q), g.cycle(q)
    assert c.period == pytest.approx(ref["period"], rel=1e-12)
    assert c.period == pytest.approx(c1.period, rel=1e-12)
    assert c.impulses[0] == pytest.approx(ref["H1"], rel=1e-12)
    assert c.impulses[1] == pytest.approx(ref["H2"], rel=1e-12)
    assert c.pressure_drop == pytest.approx(ref["dp"], rel=1e-12)
    np.testing.assert_allclose(c.impulses, k * c1.impulses, rtol=1e-12)
    assert c.pressure_drop == pytest.approx(k * c1.pressure_drop, rel=1e-12)
    np.testing.assert_allclose(c.contact_durations, k ** 0.4 * c1.contact_durations, rtol=1e-9)
    assert c.peak_torque == pytest.approx(k ** 0.6 * c1.peak_torque, rel=1e-9)


def test_the_impulse_only_scaling_keeps_the_paper_pressure_drop():
    """Why the study does not use ScaledTool: its impulse grows, its pressure drop does not."""
    from toolbox.averaged import ScaledTool
    q = 0.03
    a, b = ScaledTool(seed000(), 100.0).cycle(q), sized_tool(100.0).cycle(q)
    np.testing.assert_allclose(a.impulses, b.impulses, rtol=1e-12)
    assert a.pressure_drop == pytest.approx(seed000().cycle(q).pressure_drop, rel=1e-12)
    assert b.pressure_drop == pytest.approx(100.0 * a.pressure_drop, rel=1e-12)


def test_the_bit_carries_the_heavier_valve_body():
    j3 = seed000().valve_inertia
    assert sized_bit_inertia(1.0, 1.0) == 1.0
    assert sized_bit_inertia(300.0, 1.0) == pytest.approx(1.0 + 299.0 * j3, rel=1e-12)
    assert sized_bit_inertia(300.0, 1.0, valve_on_bit=False) == 1.0
    assert sized_tool(300.0).valve_inertia == pytest.approx(300.0 * j3, rel=1e-12)


def test_pump_limit_power_and_rating():
    """The largest tool the pump drives: standpipe pressure k_c q^2 + k dp_1(q) at the 34.5 MPa rating."""
    pump = PumpParameters()
    for q in (0.02, 0.03, 0.04):
        dp1 = seed000().cycle(q).pressure_drop
        k_max = pump_limited_scale(q, pump)
        assert k_max == pytest.approx((34.5e6 - 2e10 * q * q) / dp1, rel=1e-12)
        at = tool_figures(k_max, q, pump)
        assert at["standpipe_pressure_Pa"] == pytest.approx(34.5e6, rel=1e-9)
        assert tool_figures(0.999 * k_max, q, pump)["within_pump_rating"]
        assert not tool_figures(1.001 * k_max, q, pump)["within_pump_rating"]
        assert at["pump_power_W"] == pytest.approx(q * at["standpipe_pressure_Pa"], rel=1e-12)
        assert at["tool_power_W"] == pytest.approx(q * at["tool_pressure_drop_Pa"], rel=1e-12)
    # the numbers the docs quote: about 1280x at 20 L/s, 354x at 30 L/s, 30x at 40 L/s
    assert pump_limited_scale(0.02) == pytest.approx(1278, rel=2e-3)
    assert pump_limited_scale(0.03) == pytest.approx(353.8, rel=2e-3)
    assert pump_limited_scale(0.04) == pytest.approx(30.2, rel=5e-3)
    assert pump_limited_scale(0.06) == 0.0                       # 72 MPa of circulation alone
    assert collar_inertia_per_metre() == pytest.approx(0.635, rel=2e-3)


def test_steepest_fall_of_tucker_wang():
    """0.76 W b0 (docs/oscillator-in-plant.md: 3991 N m s/rad at 220 kN)."""
    p = seed001()
    assert steepest_fall(p) == pytest.approx(3991.0, rel=2e-3)
    assert steepest_fall(p.replace(wob=300e3)) == pytest.approx(3991.0 * 300 / 220, rel=2e-3)


# ------------------------------------------------------------------------------------------------
# The slow bit speed
# ------------------------------------------------------------------------------------------------
def test_slow_bit_speed_removes_a_periodic_impact_dither():
    """Bit angle = int w_td - twist - tool_twist; a periodic spike train in the tool twist cancels over a
    window of one period, leaving the analytic cycle mean of the slow motion (1e-4 rad/s), while the
    sampled speed is off by the spikes."""
    dt, T = 0.01, 0.1                                  # the window is exactly 10 samples
    t = np.arange(0.0, 20.0 + dt / 2, dt)
    a, om = 3.0, 2 * math.pi / 8.0                     # a slow "stick-slip" of the top drive, 8 s period
    w_td = 12.0 + a * np.sin(om * t)
    twist = 0.2 + 0.05 * np.sin(0.5 * om * t)
    rng = np.random.default_rng(1)
    spikes = rng.normal(0.0, 5e-3, 10)                 # tool-twist dither, periodic with T
    tool_twist = 1e-3 * t + spikes[np.arange(len(t)) % 10]
    slow = slow_bit_speed(t, w_td, twist, tool_twist, T)
    # analytic mean over [t - T/2, t + T/2] of w_td - twist' - 1e-3
    lo, hi = t - T / 2, t + T / 2
    mean = (12.0 * T - a / om * (np.cos(om * hi) - np.cos(om * lo))
            - 0.05 * (np.sin(0.5 * om * hi) - np.sin(0.5 * om * lo)) - 1e-3 * T) / T
    inner = slice(10, -10)
    np.testing.assert_allclose(slow[inner], mean[inner], atol=1e-4)
    phi = np.concatenate([[0.0], np.cumsum(0.5 * (w_td[1:] + w_td[:-1]) * dt)]) - twist - tool_twist
    sampled = np.gradient(phi, dt)
    assert np.max(np.abs(sampled[inner] - mean[inner])) > 0.3


# ------------------------------------------------------------------------------------------------
# The search, on a stand-in
# ------------------------------------------------------------------------------------------------
def test_search_finds_the_smallest_working_scale_on_a_stand_in():
    """Every threshold of every grid size: exact answer, within 1 + ceil(log2 n) runs per key, one run per key
    and round."""
    for n in range(1, 14):
        thresholds = {f"t{j}": j for j in range(n)} | {"none": None}
        calls: list[list] = []

        def evaluate(batch, thresholds=thresholds, calls=calls):
            calls.append(batch)
            keys = [k for k, _ in batch]
            assert len(keys) == len(set(keys))
            return {(k, i): thresholds[k] is not None and i >= thresholds[k] for k, i in batch}

        states = search_smallest(thresholds, n, evaluate)
        bound = 1 + math.ceil(math.log2(n)) if n > 1 else 1
        for key, thr in thresholds.items():
            st = states[key]
            assert st.smallest == thr, (n, key)
            assert len(st.probes) <= bound, (n, key, st.probes)
            assert st.probes[0][0] == n - 1                # the largest scale first
            if thr is None:
                assert len(st.probes) == 1                 # a negative answer costs one run
            else:
                assert st.lo == thr - 1                    # the bracket is tight
        assert len(calls) <= bound
    with pytest.raises(ValueError):
        search_smallest(["a"], 0, lambda b: {})


# ------------------------------------------------------------------------------------------------
# A tiny real sweep through the engine
# ------------------------------------------------------------------------------------------------
def test_tiny_sweep_through_the_engine_writes_files_and_dataset(cli, tmp_path):
    """The severe case, alone, 30 L/s, default link: without a tool and with the paper's tool it
    stick-slips, a 300x tool removes it (cycle-averaged SSI); the SoftSpeed-like PI needs no tool.  Runs
    in the engine's pool, each run its own file; a second call replays them all."""
    import xarray as xr
    out = tmp_path / "ts"
    argv = ["study", "tool-sizing", "--points", "220e3@120", "--flows", "30", "--dampings", "1e4",
            "--scales", "1,300", "--duration", "60", "--workers", "2", "--out", str(out), "--json"]
    code, stdout, stderr = cli(*argv)
    assert code == 0, stderr
    report = json.loads(stdout)
    assert report["runs"] == 4 and report["ran"] == 4 and report["failed_runs"] == 0
    point = report["points"][0]
    assert point["no_tool"]["alone"]["ssi"] > 0.9 and not point["no_tool"]["alone"]["free"]
    assert point["no_tool"]["softspeed"]["free"]
    alone = point["combos"]["alone"][0]
    assert alone["smallest_scale"] == 300.0 and alone["largest_failing_scale"] == 1.0
    assert [p["scale"] for p in alone["probes"]] == [1.0, 300.0]
    ssi1, ssi300 = (p["ssi"] for p in alone["probes"])
    assert ssi1 > 0.9 and ssi300 < 0.2
    at = alone["at_smallest"]
    assert at["tool_pressure_drop_Pa"] == pytest.approx(300 * seed000().cycle(0.03).pressure_drop, rel=1e-9)
    assert at["pump_power_W"] == pytest.approx(0.03 * (18e6 + at["tool_pressure_drop_Pa"]), rel=1e-9)
    assert alone["within_pump_rating"] is True
    assert point["combos"]["softspeed"][0]["answer"] == "no tool needed"
    cases = sorted((out / "cases").glob("*.json"))
    assert len(cases) == 4
    for name in ("tool_sizing.json", "tool_sizing.md", "tool_sizing.nc", "tool_sizing.png"):
        assert (out / name).stat().st_size > 0
    with xr.open_dataset(out / "tool_sizing.nc", engine="scipy") as ds:
        assert ds["smallest_scale"].dims == ("point", "strategy", "flow_lps", "damping")
        sel = dict(point="220kN@120rpm", flow_lps=30.0, damping=1e4)
        assert float(ds["smallest_scale"].sel(strategy="alone", **sel)) == 300.0
        assert float(ds["smallest_scale"].sel(strategy="softspeed", **sel)) == 0.0
        assert float(ds["tool_pressure_drop_Pa"].sel(strategy="alone", **sel)) == pytest.approx(
            at["tool_pressure_drop_Pa"], rel=1e-12)
        assert float(ds["ssi_no_tool"].sel(point="220kN@120rpm", strategy="alone")) == pytest.approx(
            point["no_tool"]["alone"]["ssi"], rel=1e-12)
    # every case file holds the run's own numbers, and a second call replays them
    by_scale = {json.loads(p.read_text())["labels"]["scale"]: json.loads(p.read_text()) for p in cases
                if json.loads(p.read_text())["labels"]["strategy"] == "alone"}
    assert by_scale[300.0]["ssi"] == pytest.approx(ssi300, rel=1e-12)
    code, stdout, _ = cli(*argv)
    again = json.loads(stdout)
    assert code == 0 and again["ran"] == 0 and again["skipped_done"] == 4
    assert again["points"][0]["combos"]["alone"][0]["smallest_scale"] == 300.0


# ------------------------------------------------------------------------------------------------
# The command line
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("args, fragment", [
    (["--flows", "30,abc"], "--flows"),
    (["--flows", "70"], "outside the pump's range"),
    (["--points", "220@120"], "newtons"),
    (["--points", "220e3-120"], "WOB@RPM"),
    (["--scales", "300,100"], "ascending"),
    (["--dampings", "-5"], "> 0"),
    (["--controllers", "ztorque"], "known are"),
    (["--duration", "5"], "> 10 s"),
    (["--workers", "0"], "--workers"),
])
def test_bad_input_exits_2_with_one_line(cli, tmp_path, args, fragment):
    code, out, err = cli("study", "tool-sizing", "--out", str(tmp_path / "x"), *args)
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], err
    assert not (tmp_path / "x").exists()


def test_parse_points_and_strategies():
    assert parse_points("220e3@120, 250e3@80") == ((220e3, 120.0), (250e3, 80.0))
    assert set(CONTROLLERS) == {"alone", "softspeed"}
