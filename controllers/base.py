"""The contracts of the closed loop, in the spirit of do-mpc's ``make_step``.

* :class:`Controller`: ``reset(context)`` and ``step(t, measurement, estimate=None) -> Command``.
  A controller says which actuators it drives (``drives``, a subset of
  :data:`toolbox.closed_loop.ACTUATORS`); the runner holds the others at their set values.
* :class:`Estimator`: ``reset(context)`` and ``update(t, measurement) -> Estimate``.

The data that flow around the loop (:class:`~toolbox.closed_loop.Measurement`,
:class:`~toolbox.closed_loop.Command`, :class:`~toolbox.closed_loop.Estimate`,
:class:`~toolbox.closed_loop.ControlContext`) are defined next to the runner in
:mod:`toolbox.closed_loop` and re-exported here, so that imports flow one way
(controllers -> toolbox).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from toolbox.closed_loop import ACTUATORS, Command, ControlContext, Estimate, Measurement

__all__ = ["Controller", "Estimator", "Command", "ControlContext", "Estimate", "Measurement", "ACTUATORS"]


class Controller(ABC):
    """A controller: a small object with state, reset by the runner.

    Attributes
    ----------
    name : str
        Its name in logs and reports.
    drives : tuple of str
        The actuators it drives: at most one of ``speed_reference`` and ``motor_torque``, and
        optionally ``flow``.
    """

    name: str = "controller"
    drives: tuple[str, ...] = ()

    @abstractmethod
    def reset(self, context: ControlContext) -> None:
        """Forget all state; take the sample time, set points and design parameters from ``context``."""

    @abstractmethod
    def step(self, t: float, measurement: Measurement, estimate: Estimate | None = None) -> Command:
        """The command for the next controller sample (it takes effect after the computation delay)."""


class Estimator(ABC):
    """An estimator of the string's state (and of slowly varying parameters) from measurements."""

    name: str = "estimator"

    @abstractmethod
    def reset(self, context: ControlContext) -> None:
        """Forget all state; start from the rest state of the string."""

    @abstractmethod
    def update(self, t: float, measurement: Measurement) -> Estimate:
        """Take the measurement of drive sample ``t`` and return the estimate at ``t``."""
