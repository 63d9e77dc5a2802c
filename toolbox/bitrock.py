"""Bit-rock interaction laws, written once for numpy and CasADi alike.

* ``tucker-wang`` (seed 001, Eq. 8): ``T = W b0 (tanh(b1 w) + b2 w / (1 + b3 w^2))``.
  Near zero speed it is a steep viscous law (slope ``W b0 (b1 + b2)``, 55 kN m s/rad
  at 220 kN): the bit *creeps* instead of sticking.
* ``stribeck``: static friction falling to a kinetic level,
  ``T = W b0 [s_k + (s_s - s_k) exp(-|w|/w_s)] tanh(w / w_reg)``.  ``w_reg`` is a small
  regularisation speed (default 0.01 rad/s): below the static torque the bit is held
  (speeds of order w_reg), above it the bit breaks free.  The defaults match the
  Tucker-Wang peak (~2.5 W b0), its drilling level at 12.57 rad/s (~1.1 W b0) and its fall
  (decay speed w_s = 3 rad/s); the steepest fall is 1.4 W b0 / w_s = 0.47 W b0 (2.4 kN m s/rad
  at 220 kN), gentler than Tucker-Wang's 0.76 W b0.  Near zero the slope is
  s_s W b0 / w_reg (1.3e6 N m s/rad at 220 kN): stiff, which the BDF integrators handle.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BIT_ROCK_LAWS", "bit_rock_torque"]

BIT_ROCK_LAWS = ("tucker-wang", "stribeck")

# |w| is smoothed as sqrt(w^2 + eps^2) so the CasADi Jacobian exists at w = 0.
_ABS_EPS = 1e-6  # rad/s, far below w_reg


def _ops(speed):
    if isinstance(speed, (float, int, np.ndarray, np.floating)):
        return np
    import casadi as ca
    return ca


def bit_rock_torque(law: str, speed, P) -> object:
    """Bit torque [N m] at bit speed ``speed`` [rad/s].

    Parameters
    ----------
    law : {"tucker-wang", "stribeck"}
    speed : float, ndarray or casadi symbol
    P : mapping
        Parameter name -> value or symbol (needs ``wob``, ``b0`` and the law's constants).
    """
    ops = _ops(speed)
    if law == "tucker-wang":
        return P["wob"] * P["b0"] * (ops.tanh(P["b1"] * speed) + P["b2"] * speed / (1.0 + P["b3"] * speed**2))
    if law == "stribeck":
        abs_speed = ops.sqrt(speed**2 + _ABS_EPS**2)
        level = P["stribeck_kinetic"] + (P["stribeck_static"] - P["stribeck_kinetic"]) * ops.exp(
            -abs_speed / P["stribeck_velocity"])
        return P["wob"] * P["b0"] * level * ops.tanh(speed / P["stribeck_regularisation"])
    raise ValueError(f"bit-rock law {law!r}: must be one of {', '.join(BIT_ROCK_LAWS)}")
