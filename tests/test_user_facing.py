"""What a new user meets first: the examples (the Python API), figures of saved results, units on
screen, named gain margins, stated defaults, and every figure command writing its files.

Every run here is short (torsion only or a few seconds of the coupled plant): the module takes
about half a minute on 2 cores.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import SIMULATE_KEYS

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))


def _png(path: Path) -> None:
    assert path.exists(), f"{path} not written"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000, path


# -- the examples: the README's Python API, run as a user runs them ---------------------------------
def test_every_capability_has_an_example():
    assert {p.stem for p in EXAMPLES} >= {"simulate_and_metrics", "linear_model", "closed_loop"}


@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.stem)
def test_example_runs(script, tmp_path):
    proc = subprocess.run([sys.executable, str(script), str(tmp_path)], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path, env={**_env(), "STICKSLIP_EXAMPLE_DURATION": "30"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip()
    assert list(tmp_path.glob("*.png")) or list(tmp_path.glob("*.mat"))
    for png in tmp_path.glob("*.png"):
        _png(png)


def _env() -> dict:
    import os
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    return env


# -- saved results and `stickslip plot` ----------------------------------------------------------
def test_simulate_out_writes_data_metrics_and_figure(cli, tmp_path):
    stem = tmp_path / "run"
    code, out, err = cli("simulate", "--duration", "5", "--coupling", "one-way", "--out", str(stem), "--json")
    assert code == 0, err
    printed = json.loads(out)
    assert SIMULATE_KEYS <= set(printed)
    meta = json.loads(stem.with_suffix(".json").read_text())
    assert meta["format"] == "stickslip.SimulationResult/1"
    # the saved JSON carries the run's metrics, over the same window as printed
    for key in ("ssi", "stick_fraction", "stick_fraction_creep", "mean_bit_speed", "whirl_frequency_hz",
                "window_start", "window_end"):
        if printed[key] is None:
            assert meta["metrics"][key] is None
        else:
            assert meta["metrics"][key] == pytest.approx(printed[key])
    _png(stem.with_suffix(".png"))

    # `stickslip plot` redraws it, with chosen signals, to a chosen file
    code, out, err = cli("plot", str(stem), "--signals", "bit_torque", "contact_force", "--out",
                         str(tmp_path / "signals.png"))
    assert code == 0, err
    _png(tmp_path / "signals.png")
    code, out, err = cli("plot", str(stem.with_suffix(".json")))
    assert code == 0, err
    assert f"wrote {stem.with_suffix('.png')}" in out

    code, out, err = cli("plot", str(stem), "--signals", "nope")
    assert code == 2 and "unknown signal 'nope'" in err and len(err.strip().splitlines()) == 1
    code, out, err = cli("plot", str(tmp_path / "missing"))
    assert code == 2 and "no such file" in err


def test_save_without_metrics_argument_stores_the_default_window(tmp_path):
    from toolbox.metrics import compute_metrics
    from toolbox.parameters import seed001
    from toolbox.simulation import SimulationResult, simulate
    res = simulate(seed001(), coupling="none", duration=20.0, dt=1e-2, progress=True)
    path = res.save(tmp_path / "r")
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["metrics"]["ssi"] == pytest.approx(compute_metrics(res).ssi)
    assert np.array_equal(SimulationResult.load(path)["bit_speed"], res["bit_speed"])


def test_plot_closed_loop_directory(cli, tmp_path):
    code, out, err = cli("closed-loop", "--controller", "softspeed", "--coupling", "none", "--duration", "5",
                         "--out", str(tmp_path))
    assert code == 0, err
    code, out, err = cli("plot", str(tmp_path), "--out", str(tmp_path / "replot.png"))
    assert code == 0, err
    _png(tmp_path / "replot.png")
    code, out, err = cli("plot", str(tmp_path / "closed_loop.npz"), "--signals", "measured.surface_torque",
                         "applied.motor_torque", "--out", str(tmp_path / "measured.png"))
    assert code == 0, err
    _png(tmp_path / "measured.png")
    # a truncated log (issue 20: it died with zipfile.BadZipFile) is refused in one line, exit 2
    log = tmp_path / "closed_loop.npz"
    log.write_bytes(log.read_bytes()[: log.stat().st_size // 2])
    code, out, err = cli("plot", str(tmp_path), "--out", str(tmp_path / "again.png"))
    assert code == 2 and "damaged closed-loop result" in err and len(err.strip().splitlines()) == 1, err


# -- on screen ---------------------------------------------------------------------------------
def test_simulate_text_has_units_and_leads_with_the_creep(cli):
    code, out, err = cli("simulate", "--coupling", "none", "--duration", "40", "--no-progress")
    assert code == 0, err
    lines = {ln.split()[0]: ln for ln in out.splitlines()[1:] if ln.strip()}
    assert "rad/s (" in lines["mean_bit_speed"] and "rpm)" in lines["mean_bit_speed"]
    assert lines["stick_slip_period"].split()[2] == "s" or "-" in lines["stick_slip_period"]
    keys = [ln.split()[0] for ln in out.splitlines()[1:] if ln.strip()]
    assert keys.index("stick_fraction_creep") < keys.index("stick_fraction")
    # the severe case: no sample below 0.1 rad/s, and the line says why
    assert lines["stick_fraction"].split()[1] == "0" and "creeps" in lines["stick_fraction"]
    assert "120 rpm" in out.splitlines()[0]


def test_lower_gain_margin_is_named_in_db():
    from controllers.speed_control import softspeed_tuning, stiff_pi, torque_plant
    from toolbox.frequency import loop_margins
    from toolbox.parameters import seed001
    p = seed001()
    P = torque_plant(p).select(["motor_torque"], ["top_drive_speed"]).sys
    for tuning, db in ((softspeed_tuning(p), -34.0), (stiff_pi(p), -65.0)):
        m = loop_margins(tuning.transfer_function() * P)
        assert m.gain_margin_kind == "lower" and m.lower_gain_margin_db == pytest.approx(db, abs=0.1)
        assert not np.isfinite(m.upper_gain_margin)
        assert m.gain_margin_text().startswith(f"lower GM {db:.1f} dB")
        d = m.as_dict()
        assert d["lower_gain_margin_db"] == pytest.approx(db, abs=0.1) and d["upper_gain_margin_db"] is None


def test_classical_design_prints_after_start_up_torque_and_lower_gm(cli, tmp_path):
    code, out, err = cli("study", "classical-design", "--duration", "40", "--out", str(tmp_path))
    assert code == 0, err
    assert out.count("lower GM -") == 2 and "GM -34 dB" not in out
    assert out.count("peak surface torque after start-up") == 2 and "(120 rpm)" in out
    for name in ("loop_bode.png", "loop_nyquist.png", "time_traces.png"):
        _png(tmp_path / name)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["softspeed"]["margins"]["gain_margin_kind"] == "lower"


@pytest.mark.parametrize("argv, fragments", [
    (["simulate"], ["two-way", "torsion only"]),
    (["linearize"], ["torsion only", "two-way"]),
    (["map"], ["torsion only", "./out/map"]),
    (["study", "classical-design"], ["torsion only", "./out/classical-design"]),
    (["reproduce", "lateral-torsional"], ["--duration", "--set", "eccentricity"]),
    (["reproduce", "oscillator"], ["20, 25 and 30 L/s"]),
    (["plot"], ["--signals", "RESULT"]),
])
def test_help_states_the_defaults(argv, fragments, capsys):
    from studies.cli import main
    with pytest.raises(SystemExit) as exc:
        main(argv + ["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for fragment in fragments:
        assert fragment in text, (argv, fragment)


def test_bench_duration_reaches_the_oscillator_section(cli, monkeypatch):
    from studies import bench_oscillator, bench_simulate
    seen = {}

    def fake_simulate(**kw):
        seen["simulate"] = kw["duration"]
        return {"duration_s": kw["duration"], "scipy_horizon_s": 1.0, "cases": []}

    def fake_oscillator(**kw):
        seen["oscillator"] = kw["duration"]
        return {"case": "c", "duration_s": kw["duration"], "repeats": 1, "target_s": 5.0, "rows": [],
                "best_pulse_resolved_s": 1.0, "no_oscillator_s": 0.5, "meets_target": None}

    def fake_accuracy(**kw):
        seen["accuracy"] = kw["duration"]
        return {"duration_s": kw["duration"], "horizon_s": 10.0, "window_start_s": 4.9, "cases": []}

    monkeypatch.setattr(bench_simulate, "run", fake_simulate)
    monkeypatch.setattr(bench_simulate, "accuracy", fake_accuracy)
    monkeypatch.setattr(bench_oscillator, "run", fake_oscillator)
    code, out, err = cli("bench", "simulate", "--duration", "7", "--no-progress")
    assert code == 0, err
    assert seen == {"simulate": 7.0, "oscillator": 7.0, "accuracy": 7.0}
    assert "target is for 100 s" in out and "accuracy against cvodes rtol 1e-10" in out
    seen.clear()
    code, out, err = cli("bench", "simulate", "--duration", "7", "--no-progress", "--no-accuracy")
    assert code == 0, err
    assert "accuracy" not in seen


def test_bench_accuracy_table_names_a_missed_goal():
    from studies.bench_simulate import format_accuracy
    row = {"solver": "cvodes", "rtol": 1e-7, "wall_s": 4.8, "max_bit_speed_error_horizon": 6e-3,
           "relative_error": {"ssi": 1e-4, "whirl_frequency_hz": 0.0, "contact_fraction": 0.0},
           "bit_speed_within_1e-3": False, "metrics_within_1pct": True}
    ok = {**row, "solver": "radau", "wall_s": 2.0, "max_bit_speed_error_horizon": 4e-5, "bit_speed_within_1e-3": True}
    report = {"duration_s": 100.0, "horizon_s": 10.0, "window_start_s": 70.0, "cases": [
        {"label": "case 3", "reference_wall_s": 8.0, "cvodes_over_radau": 2.4, "solvers": [row, ok],
         "reference_metrics": {"ssi": 0.002, "whirl_frequency_hz": -7.59, "contact_fraction": 1.0}}]}
    text = format_accuracy(report)
    assert "cvodes  rtol 1e-07" in text and "GOAL MISSED" in text.splitlines()[2]
    assert "[ok]" in text.splitlines()[3] and "2.4x faster than cvodes at the same rtol" in text


# -- every figure command writes its files -------------------------------------------------------
def test_reproduce_lateral_torsional_figures(cli, tmp_path):
    # 6 s per case: too short for the paper's claims, long enough for every figure (and its spectrogram)
    code, out, err = cli("reproduce", "lateral-torsional", "--duration", "6", "--out", str(tmp_path), "--no-progress")
    assert code == 0, err
    assert "creep" in out and "rad/s" in out.splitlines()[2]
    for name in ("fig2_time_histories.png", "fig3_orbits.png", "fig4_whirl_spectrograms.png"):
        _png(tmp_path / name)


def test_reproduce_oscillator_figures(cli, tmp_path):
    code, out, err = cli("reproduce", "oscillator", "--out", str(tmp_path))
    assert code == 0, err
    for name in ("fig07_period_vs_flow.png", "fig09_torque_vs_flow.png", "fig10_valve_speed.png",
                 "fig11_valve_angle.png", "fig12_string_angle.png", "fig13_string_speed.png"):
        _png(tmp_path / name)


def test_map_figure(cli, tmp_path):
    code, out, err = cli("map", "--wob-range", "150e3", "250e3", "2", "--speed-range", "6", "14", "2",
                         "--duration", "30", "--eigen-resolution", "11", "--out", str(tmp_path), "--no-progress")
    assert code == 0, err
    _png(tmp_path / "stability_map.png")
    assert (tmp_path / "map.json").exists()


def test_readme_python_api_snippets_run(tmp_path, monkeypatch):
    # The README's "Python API" section, executed block after block in one namespace (as a user pastes it).
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Python API"):]
    section = section[:section.index("\n## ", 4)]
    blocks = [b.split("```", 1)[0] for b in section.split("```python\n")[1:]]
    assert len(blocks) >= 3
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102 - the README's own code
    assert (tmp_path / "out" / "run.npz").exists() and (tmp_path / "out" / "plant.mat").exists()
    _png(tmp_path / "out" / "run.png")


def test_the_coarse_string_strategy_file_reaches_the_nmpc_and_the_ekf():
    """examples/coarse-string-nmpc.toml (docs/robustness.md's command) puts the 3-element design model in both."""
    from pathlib import Path

    from studies.benchmark import resolve_strategies
    path = Path(__file__).resolve().parents[1] / "examples" / "coarse-string-nmpc.toml"
    strategies = {s.name: s for s in resolve_strategies(None, str(path))}
    n3 = strategies["nmpc-speed-n3"]
    assert n3.options == {"string_elements": 3} and n3.estimator_options == {"string_elements": 3}
    assert strategies["nmpc-speed"].options == {}
    mhe = strategies["nmpc-speed-n3-mhe"]                 # the MHE on the same model (docs/robustness.md)
    assert mhe.estimator == "mhe" and mhe.estimator_options == {"string_elements": 3} == mhe.options
    from studies.closed_loop_study import make_estimator
    assert make_estimator(mhe.estimator, mhe.estimator_options).ekf.string_elements == 3
    fr = strategies["nmpc-speed-n3-friction"]
    assert fr.options["string_friction"] is True and fr.estimator_options["string_friction"] is True
    assert strategies["nmpc-speed-n3-friction-scale"].estimator_options["friction_scale"] is True
