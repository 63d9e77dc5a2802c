"""Shared test helpers."""

from __future__ import annotations

import pytest

from studies.cli import main

# The `stickslip simulate --json` keys named in the foundation issue: a public contract.
SIMULATE_KEYS = frozenset({"ssi", "stick_fraction", "mean_bit_speed", "max_bit_speed", "min_bit_speed",
                           "stick_slip_period", "whirl_frequency_hz", "contact_fraction",
                           "max_radial_displacement", "wall_time_s"})


@pytest.fixture
def cli(capsys):
    """Run `stickslip ARGS...` in-process; returns (exit code, stdout, stderr)."""
    def run(*argv):
        code = main(list(argv))
        captured = capsys.readouterr()
        return code, captured.out, captured.err
    return run
