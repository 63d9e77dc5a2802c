"""Command line of the oscillator in the plant (issue 3): `stickslip oscillator`, `simulate --flow`,
`reproduce oscillator`, `study oscillator-only` and the oscillator part of `bench simulate`."""

from __future__ import annotations

import json

import pytest

from conftest import SIMULATE_KEYS

SUMMARY_KEYS = {"period_s", "frequency_hz", "impulses_Nms", "peak_torque_Nm", "mean_abs_torque_Nm",
                "contact_duration_s", "pressure_drop_Pa"}


def test_oscillator_json(cli):
    code, out, err = cli("oscillator", "--flow", "30", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert SUMMARY_KEYS <= set(data)
    assert data["period_s"] == pytest.approx(0.09417, rel=1e-3)          # docs/oscillator.md table
    assert data["frequency_hz"] == pytest.approx(10.619, rel=1e-3)
    assert len(data["impulses_Nms"]) == 4
    assert data["impulses_Nms"][0] == pytest.approx(0.1746, rel=1e-3)
    assert data["impulses_Nms"][2] == pytest.approx(-0.1746, rel=1e-3)
    assert data["peak_torque_Nm"] == pytest.approx(1690, rel=2e-3)
    assert data["pressure_drop_Pa"] == pytest.approx(46.64e3, rel=1e-3)


def test_oscillator_text_and_preset(cli):
    code, out, _ = cli("oscillator", "--preset", "seed000", "--flow", "20")
    assert code == 0 and "141.3 ms" in out and "pressure drop" in out


@pytest.mark.parametrize("argv, message", [
    (["oscillator", "--flow", "0"], "must be > 0"),
    (["oscillator", "--flow", "abc"], "'abc' is not a number"),
    (["oscillator", "--flow", "30", "--preset", "nope"], "unknown oscillator preset 'nope'"),
    (["oscillator", "--flow", "30000"], "implausibly large"),
    (["simulate", "--oscillator", "averaged"], "needs --flow"),
    (["simulate", "--flow", "-1"], "must lie in [0, 200] L/s"),
    (["study", "oscillator-only", "--laws", "coulomb"], "unknown bit-rock law"),
])
def test_bad_input_is_one_line_and_exit_2(cli, argv, message):
    code, out, err = cli(*argv)
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1


def test_simulate_with_flow(cli):
    code, out, err = cli("simulate", "--coupling", "none", "--flow", "30", "--duration", "3",
                             "--json")
    assert code == 0, err
    data = json.loads(out)
    assert SIMULATE_KEYS <= set(data)
    assert data["flow_lps"] == 30.0
    assert data["mean_bit_speed"] > 0
    assert data["ssi_slow"] is not None and data["ssi_slow"] <= data["ssi"] + 1e-9


def test_simulate_averaged_and_stribeck(cli):
    code, out, err = cli("simulate", "--coupling", "none", "--flow", "25", "--oscillator", "averaged",
                             "--bit-rock", "stribeck", "--tool-scale", "10", "--duration", "2", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert data["flow_lps"] == 25.0 and SIMULATE_KEYS <= set(data)


def test_simulate_without_flow_keeps_the_foundation_keys(cli):
    code, out, err = cli("simulate", "--coupling", "none", "--duration", "2", "--bit-dof", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert SIMULATE_KEYS <= set(data) and "flow_lps" not in data


def test_reproduce_oscillator(cli, tmp_path):
    code, out, err = cli("reproduce", "oscillator", "--out", str(tmp_path))
    assert code == 0, err
    assert (tmp_path / "report.json").exists()
    assert list(tmp_path.glob("*.png"))


def test_study_oscillator_only_short(cli, tmp_path):
    code, out, err = cli("study", "oscillator-only", "--duration", "2", "--laws", "tucker-wang",
                             "--scales", "1,100", "--flows", "0,30", "--no-validate", "--no-sensitivity",
                             "--out", str(tmp_path))
    assert code == 0, err
    assert "conclusion:" in out and "verdicts:" in out
    assert (tmp_path / "oscillator_only.png").exists()
    report = json.loads((tmp_path / "report.json").read_text())
    assert len(report["rows"]) == 4
    assert {(r["scale"], r["flow_lps"]) for r in report["rows"]} == {(1.0, 0.0), (1.0, 30.0), (100.0, 0.0),
                                                                      (100.0, 30.0)}


def test_bench_oscillator_report_format():
    from studies import bench_oscillator
    report = {"case": "c", "duration_s": 100.0, "repeats": 1, "target_s": 5.0, "best_pulse_resolved_s": 4.0,
              "meets_target": True,
              "rows": [{"name": "pulses (funnel)", "jit": False, "wall_time_s": 4.0, "build_s": 0.1, "nsteps": 10,
                        "ssi": 1.0}, {"name": "averaged + JIT", "error": "no compiler"}]}
    text = bench_oscillator.format_report(report)
    assert "meets the 5 s target" in text and "failed: no compiler" in text


def test_bench_targets_are_also_judged_as_speed_ups_measured_in_the_same_run(monkeypatch):
    # The absolute targets were set on another day's machine; each bench also judges them as the
    # speed-up they asked for over CVODES (7.6 s -> 5 s: 1.52x; 2.5 s -> 1 s: 2.5x) in its own run.
    from studies import bench_oscillator, bench_simulate
    times = {"pulses (funnel), CVODES + JIT": 9.0, "pulses (funnel), Radau (default)": 6.3}

    class FakeSim:
        stats = {"nsteps": 1}

        def run(self, params, duration):
            return self

    def variants():
        return [(name, lambda jit: FakeSim(), False) for name in times]

    # perf_counter per variant: before and after building, before and after its one timed run
    clock = iter([0.0, 0.0, 0.0, 9.0, 0.0, 0.0, 0.0, 6.3])
    monkeypatch.setattr(bench_oscillator, "_variants", variants)
    monkeypatch.setattr(bench_oscillator.time, "perf_counter", lambda: next(clock))
    monkeypatch.setattr("toolbox.metrics.compute_metrics",
                        lambda result, window_start: type("M", (), {"ssi": 1.0, "stick_fraction_creep": 0.0,
                                                                    "mean_bit_speed": 1.0})())
    report = bench_oscillator.run(repeats=1)
    t = report["target_speedup"]
    assert t["asked"] == pytest.approx(1.52) and t["measured"] == pytest.approx(9.0 / 6.3) and not t["met"]
    assert "asks 1.52x): NOT met" in bench_oscillator.format_report(report)
    # bench simulate: the same judgement from the case's rows
    entry = {"case": "two-way, case 3", "target_s": 1.0, "target_met": False, "headline": "radau", "stickslip": [],
             "target_speedup": {"asked": 2.5, "measured": 4.0, "met": True, "baseline_s": 2.5}}
    text = bench_simulate.format_report({"duration_s": 100.0, "scipy_horizon_s": 10.0, "cases": [entry]})
    assert "NOT met by radau" in text and "4.0x (the target, 2.5 s -> 1 s when set, asks 2.5x): met" in text


def test_study_conclusion_states_the_damping_caveat():
    from studies.oscillator_only import conclusion, verdicts
    row = dict(law="stribeck", scale=100.0, stick_fraction=0.1, stick_slip_period=8.2, mean_bit_speed=13.0,
               min_bit_speed=0.0, max_bit_speed=27.0)
    rows = [dict(row, flow_lps=0.0, ssi=1.05, stick_fraction_creep=0.14),
            dict(row, flow_lps=35.0, ssi=1.04, stick_fraction_creep=0.13)]
    sens = [dict(law="stribeck", tool_damping=5000.0, scale=1.0, flow_lps=0.0, ssi=1.05, stick_fraction_creep=0.14,
                 stick_fraction=0.1),
            dict(law="stribeck", tool_damping=5000.0, scale=100.0, flow_lps=35.0, ssi=0.01,
                 stick_fraction_creep=0.0, stick_fraction=0.0)]
    text = conclusion({"verdicts": verdicts(rows), "damping_sensitivity": sens})
    assert text.startswith("With the default tool link, stick-slip remains in every case")
    assert "BUT the answer depends on the tool link" in text and "stribeck x100 at 35 L/s" in text
