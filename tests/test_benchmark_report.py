"""The benchmark report a user reads first (issue 20): the opening sentences and the heat map's numbers.

A synthetic report (no runs): the sentences must carry the numbers of the KPIs they summarise.
"""

from __future__ import annotations

from studies.benchmark import _cell_text, _opening


def _report(ssi: dict, success: dict, scenarios=("startup-severe",)) -> dict:
    controllers = {"open-loop": "stiff-pi", "oscillator-only": "oscillator-only", "softspeed": "softspeed",
                   "nmpc": "nmpc"}
    kpis = {n: {"ssi": v, "pump_energy_J": 16.2e6 if n == "oscillator-only" else 0.0,
                "top_drive_energy_J": 2.64e6 if v > 0.2 else 2.23e6, "peak_surface_torque": 14.7e3 if v > 0.2 else 5.9e3,
                "controller_time_median_ms": 29.4 if n == "nmpc" else 0.006,
                "verdict": ["stick-slip"] if v >= 0.2 else [] if success[n] else ["backward whirl"]}
            for n, v in ssi.items()}
    return {"free_ssi": 0.2, "scenarios": [{"name": s} for s in scenarios],
            "strategies": [{"name": n, "controller": controllers[n]} for n in ssi],
            "kpis": {s: kpis for s in scenarios}, "success": {s: dict(success) for s in scenarios}}


def test_the_opening_names_the_free_strategies_the_ratio_and_the_cost():
    ssi = {"open-loop": 1.04, "oscillator-only": 1.03, "softspeed": 0.000219, "nmpc": 0.00288}
    text = _opening(_report(ssi, {n: v < 0.2 for n, v in ssi.items()}))
    assert text.startswith("On startup-severe, 2 of 4 strategies are free by the verdict (no stick-slip, no backward "
                           "whirl or sustained contact, the bit at its set point over the KPI window): softspeed and "
                           "nmpc; open-loop (SSI 1.04: stick-slip) and oscillator-only (SSI 1.03: stick-slip) are not.")
    # 1.03 / 0.00288 = 358 -> 360; 1.03 / 0.000219 = 4703 -> 4700 (two significant digits)
    assert "Against the oscillator alone (oscillator-only, SSI 1.03) their SSI is 360 times lower (nmpc, 0.00288) " \
           "to 4700 times lower (softspeed, 0.000219)." in text
    assert ("They cost 0 MJ of pump energy (oscillator-only: 16.2 MJ), 2.23 MJ of top-drive energy (2.64 MJ), a peak "
            "surface torque over the window of 5.9 kN m (14.7 kN m) and at most 29.4 ms median per controller step "
            "(nmpc).") in text
    assert text.count(". ") + 1 == 3                                   # three sentences


def test_the_opening_says_when_nothing_is_free_and_counts_across_scenarios():
    ssi = {"open-loop": 1.04, "oscillator-only": 1.03}
    text = _opening(_report(ssi, {"open-loop": False, "oscillator-only": False}))
    assert text == "On startup-severe no strategy is free by the verdict (no stick-slip, no backward whirl or " \
                   "sustained contact, the bit at its set point over the KPI window); the lowest SSI is 1.03 " \
                   "(oscillator-only)."
    ssi = {"open-loop": 1.04, "softspeed": 0.01}
    report = _report(ssi, {"open-loop": False, "softspeed": True}, scenarios=("startup-severe", "wob-step"))
    report["success"]["wob-step"]["softspeed"] = False
    assert _opening(report).endswith("Over all scenarios, free in some: softspeed (startup-severe only); in none: "
                                     "open-loop.")
    # the oscillator alone free too, a controller worse than it: "times higher", never "0.063 times lower"
    ssi = {"oscillator-only": 0.000838, "softspeed": 0.000144, "nmpc": 0.0133}
    text = _opening(_report(ssi, {n: True for n in ssi}))
    assert "(oscillator-only, SSI 0.000838, free here too) their SSI is 16 times higher (nmpc, 0.0133) to 5.8 " \
           "times lower (softspeed, 0.000144)." in text


def test_heat_map_cells_read_apart():
    assert [_cell_text(v) for v in (0.0002, 0.003, 0.000219, 1.0354, 0.2)] == ["0.0002", "0.003", "0.00022", "1.04",
                                                                                "0.2"]
    assert _cell_text(float("nan")) == "-"


def test_a_low_ssi_that_whirls_backward_is_named_not_free_with_its_criterion():
    # issue 16: SSI 0.0002 with the BHA rolling on the wall is not free; the opening says which criterion failed
    ssi = {"open-loop": 1.04, "softspeed": 0.0002, "nmpc": 0.003}
    text = _opening(_report(ssi, {"open-loop": False, "softspeed": False, "nmpc": True}))
    assert ": nmpc; open-loop (SSI 1.04: stick-slip) and softspeed (SSI 0.0002: backward whirl) are not." in text


def test_the_headline_best_controller_is_the_free_one_not_a_quiet_torsion_on_the_wall():
    """startup-severe as measured: softspeed-pendulum has the lowest SSI (0.000219) but rolls on the wall; the best
    is the free controller with the lowest SSI (nmpc, 0.00282).  With none free, the lowest SSI, said so."""
    from types import SimpleNamespace

    from studies.benchmark import _report
    from studies.scenarios import Strategy, scenario_library

    scenario = scenario_library()["startup-severe"]
    strategies = [Strategy("open-loop", "stiff-pi"), Strategy("softspeed-pendulum", "softspeed-pendulum"),
                  Strategy("nmpc", "nmpc", "ekf")]

    def result(ssi, free, failing=()):
        return {"status": "completed", "kpis": {"ssi": ssi, "free": free, "verdict": list(failing)},
                "verdict_reasons": [f"{f}" for f in failing]}

    sweep = SimpleNamespace(ran=3, skipped=0, failed=0, wall_time_s=1.0)
    results = {("startup-severe", "open-loop"): result(1.13, False, ["stick-slip"]),
               ("startup-severe", "softspeed-pendulum"): result(0.000219, False, ["backward whirl"]),
               ("startup-severe", "nmpc"): result(0.00282, True)}
    h = _report([scenario], strategies, results, sweep)["headline"][0]
    assert (h["best_controller"], h["best_controller_ssi"], h["best_controller_free"]) == ("nmpc", 0.00282, True)
    assert h["open_loop_free"] is False
    results[("startup-severe", "nmpc")] = result(1.5, False, ["stick-slip"])
    h = _report([scenario], strategies, results, sweep)["headline"][0]
    assert (h["best_controller"], h["best_controller_free"]) == ("softspeed-pendulum", False)
