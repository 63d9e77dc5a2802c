"""The paper's five lateral-torsional cases and the torsion-only rows (seed 001, Fig. 2-4).

The study runs once per module (~15-20 s for the nine 100 s runs); the regime
claims are asserted with the tolerances of the study's checks.
"""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from studies.reproduce_lateral_torsional import CASES, PAPER_EQ13_HZ, Case, format_report, main, run

OMEGA_LOW = 10.47


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce_lateral_torsional")
    rep = run(out_dir=out)
    rep["_out"] = out
    return rep


def metrics(report, key):
    return report["cases"][key]["metrics"]


# -- the case table (fast) ------------------------------------------------------------------------
def test_case_table_matches_fig2_captions():
    paper = {c.number: (c.coupling, c.wob, c.surface_speed) for c in CASES if c.number is not None}
    assert paper == {1: ("one-way", 160e3, 12.57), 2: ("one-way", 220e3, 12.57), 3: ("two-way", 220e3, 12.57),
                     4: ("one-way", 160e3, 10.47), 5: ("two-way", 160e3, 10.47)}
    torsion = {(c.wob, c.surface_speed) for c in CASES if c.coupling == "none"}
    assert torsion == {(220e3, 12.57), (220e3, 10.47), (160e3, 12.57), (160e3, 10.47)}
    assert len({c.key for c in CASES}) == len(CASES)
    assert all(isinstance(c, Case) and c.paper_claim and c.checks for c in CASES)
    with pytest.raises(dataclasses.FrozenInstanceError):
        CASES[0].wob = 1.0  # type: ignore[misc]


def test_bad_arguments():
    with pytest.raises(ValueError, match="wob"):
        run(cases=[1], overrides={"wob": 1e5})
    with pytest.raises(ValueError, match="unknown case"):
        run(cases=[7])


# -- the regimes (one run of all cases) ------------------------------------------------------------
@pytest.mark.slow
def test_case2_severe_stick_slip_with_periodic_impacts(report):
    m = metrics(report, "case2")
    assert m["ssi"] > 0.8
    assert 0.0 < m["contact_fraction"] < 1.0
    # The stick is creep: a 0.1 rad/s threshold sees none, 0.5 rad/s does (seeds README).
    assert m["min_bit_speed"] > 0.1 and m["stick_fraction"] == 0.0 and m["stick_fraction_creep"] > 0.05
    assert m["stick_slip_period"] == pytest.approx(8.22, rel=0.02)


@pytest.mark.slow
@pytest.mark.parametrize("key", ["case1", "case4", "case5"])
def test_no_stick_slip(report, key):
    assert metrics(report, key)["ssi"] < 0.05
    assert metrics(report, key)["stick_slip_period"] is None


@pytest.mark.slow
def test_case3_stick_slip_dies_out_and_rolls_backward(report):
    c = report["cases"]["case3"]
    assert c["metrics"]["ssi"] < 0.05
    # It did slip first (the first slip throws the BHA onto the wall) ...
    assert c["transient"]["max_bit_speed"] > 1.8 * 12.57
    assert c["transient"]["first_contact_time"] is not None
    # ... then rolls backward at Eq. 14's -7.60 Hz.
    assert c["metrics"]["whirl_frequency_hz"] == pytest.approx(-7.60, rel=0.03)
    assert c["metrics"]["contact_fraction"] > 0.99


@pytest.mark.slow
def test_case4_rolls_backward(report):
    m = metrics(report, "case4")
    assert m["whirl_frequency_hz"] == pytest.approx(-6.33, rel=0.03)
    assert m["contact_fraction"] > 0.99


@pytest.mark.slow
def test_case5_forward_whirl_without_contact(report):
    m = metrics(report, "case5")
    assert m["whirl_frequency_hz"] > 0
    assert m["whirl_frequency_hz"] == pytest.approx(OMEGA_LOW / (2 * math.pi), rel=0.03)
    assert m["contact_fraction"] < 0.01
    assert m["max_radial_displacement"] < 0.5 * 0.0225


@pytest.mark.slow
def test_torsion_only_rows(report):
    for speed, period in ((12.57, 8.22), (10.47, 8.47)):
        m = metrics(report, f"torsion-220kN-{speed:.2f}")
        assert m["ssi"] > 0.8
        assert m["stick_slip_period"] == pytest.approx(period, rel=0.02)
        assert m["whirl_frequency_hz"] is None and m["contact_fraction"] is None
        assert metrics(report, f"torsion-160kN-{speed:.2f}")["ssi"] < 0.05


@pytest.mark.slow
def test_every_claim_holds_and_report_is_complete(report):
    failed = [(k, n) for k, c in report["cases"].items() for n, ok in c["holds"].items() if not ok]
    assert failed == []
    assert report["all_hold"]
    assert report["window_start"] == 70.0 and report["duration"] == 100.0
    for c in report["cases"].values():
        assert set(c["holds"]) == {chk["name"] for chk in c["checks"]}
        assert c["paper_claim"]
    text = format_report(report)
    assert "FAIL" not in text and text.count("PASS") == sum(len(c["holds"]) for c in report["cases"].values())
    clean = {k: v for k, v in report.items() if not k.startswith("_")}
    assert json.loads(json.dumps(clean))["cases"].keys() == report["cases"].keys()


@pytest.mark.slow
def test_eq13_discrepancy_is_reported(report):
    e = report["eq13"]
    assert e["paper_hz"] == PAPER_EQ13_HZ
    assert e["table1_hz_bit_torque_zero"] == pytest.approx(3.99, abs=0.005)
    assert e["table1_hz_at_12_57"] == pytest.approx(3.98, abs=0.005)
    # The stick-phase whirl of case 2 sits near -4 Hz (Eq. 13 of Table 1), not at 3.89 Hz.
    assert abs(e["case2_whirl_hz"]) == pytest.approx(e["table1_hz_at_12_57"], abs=0.25)
    assert "3.89" in format_report(report)


@pytest.mark.slow
def test_figures_written(report):
    out = report["_out"]
    for name in ("fig2_time_histories.png", "fig3_orbits.png", "fig4_whirl_spectrograms.png", "report.json"):
        path = out / name
        assert path.exists() and path.stat().st_size > 1000, name
    assert json.loads((out / "report.json").read_text())["all_hold"] is True


# -- the printed eccentricity (1.4 mm) reproduces no lateral claim -------------------------------
@pytest.mark.slow
def test_printed_eccentricity_never_reaches_the_wall():
    rep = run(cases=[3, 4], overrides={"eccentricity": 0.0014})
    assert rep["overrides"] == {"eccentricity": 0.0014}
    for key in ("case3", "case4"):
        c = rep["cases"][key]
        assert c["metrics"]["contact_fraction"] == 0.0
        assert c["transient"]["first_contact_time"] is None
        assert c["holds"]["whirl_frequency"] is False
    assert rep["cases"]["case3"]["holds"]["no_stick_slip"] is False   # no wall, no suppression
    assert not rep["all_hold"] and "FAIL" in format_report(rep)


def test_command_line_torsion_row(capsys):
    assert main(["--cases", "torsion-160kN-12.57"]) == 0
    out = capsys.readouterr().out
    assert "PASS" in out and "torsion-160kN-12.57" in out
