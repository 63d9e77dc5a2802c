"""Every strategy runs on the two-way coupled plant and is judged by the same verdict (issue 16).

Short runs (3 s from rest): the point is the contract -- the lateral KPIs are measured on the two-way
plant and ``free``/``verdict`` are :func:`toolbox.metrics.verdict` of them -- not the outcome, which
docs/whirl.md measures over 100 s.
"""

from __future__ import annotations

import math

import pytest

from studies.closed_loop_study import run_case, strategy_case
from toolbox.metrics import verdict
from toolbox.parameters import seed001


@pytest.mark.parametrize("controller", ["stiff-pi", "softspeed", "ztorque", "lmpc"])
def test_strategy_on_the_two_way_plant_is_judged_laterally(controller):
    outcome = run_case(strategy_case(controller, seed001(), coupling="two-way", duration=3.0))
    s = outcome.summary
    assert outcome.case.config().coupling == "two-way"
    # lateral KPIs exist on the two-way plant (a torsion-only plant gives None)
    assert isinstance(s["contact_fraction"], float) and 0.0 <= s["contact_fraction"] <= 1.0
    assert s["max_radial_displacement"] is not None and s["max_radial_displacement"] >= 0.0
    free, failing, _ = verdict(s, s["speed_setpoint_rpm"] * math.pi / 30.0)
    assert s["free"] is free and s["verdict"] == failing
    # 3 s from rest the bit has not reached the target: the speed criterion must fail
    assert "bit speed off set point" in s["verdict"] or "stick-slip" in s["verdict"]


def test_an_nmpc_run_reports_its_budget_and_clock_through_the_speed_advisor():
    """The NMPC runs inside the speed advisor (the telemetry watch); its summary still says what budget its solves
    had and on which clock (the CPU clock by default: a time-out does not depend on the machine's load)."""
    outcome = run_case(strategy_case("nmpc-speed", seed001(), duration=0.5))
    s = outcome.summary
    assert s["time_budget_s"] == pytest.approx(0.1) and s["budget_clock"] == "cpu"
