"""The oscillator in the plant: averaged bit-rock law, scaled tools and a pulse-aware simulator.

Three pieces (docs/oscillator-in-plant.md derives and validates them):

* :func:`averaged_bit_torque_expr` -- the **averaged model** used by
  ``ModelConfig(oscillator="averaged")``.  The tool's impacts shake the bit on the tool link
  (bit inertia J, link stiffness k and damping c).  Over one oscillator cycle the bit speed is
  ``w(t) = w_bar + v(t)``, where ``w_bar`` is the slow speed and ``v`` the fast periodic
  dither caused by the pulse train.  The averaged law is the cycle mean of the bit-rock law over
  that dither.  The dither is the periodic steady state of the bit on its link (BHA frozen),
  ``J d'' + c d' + k d = T_osc(t)``, ``v = d'``, computed with an L-stable SDIRK scheme on a
  pulse-refined grid of one cycle, the periodic initial state in closed form (2x2); at each node it
  is scaled by ``c / (c + secant slope of the law over +-|v_i|)`` (an equivalent damping: a law that
  holds the bit also holds a small dither back).  Everything is CasADi SX arithmetic: smooth and
  differentiable in the bit speed, the flow and every plant parameter.
* :class:`ScaledTool` -- a tool whose impulses are ``scale`` times those of another (same timing,
  same pulse widths, so ``scale`` times the peak torque): the "tool scaled up" of the study.
* The pulse-resolved plant's simulator lives in :mod:`toolbox.pulse_simulation`
  (:class:`~toolbox.pulse_simulation.PulseSimulator`); the slow bit speed of a result (the dither
  averaged out) is a metric, :func:`toolbox.metrics.slow_speed` (re-exported here).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .metrics import slow_speed  # noqa: F401  (re-exported: the slow bit speed is a metric of a result)

__all__ = [
    "OSCILLATOR_MIN_FLOW",
    "ScaledTool",
    "effective_flow",
    "averaged_bit_torque_expr",
    "averaged_bit_torque",
    "dither_waveform",
    "slow_speed",
]

#: Below this flow [m^3/s] (0.1 L/s) the tool's torque fades linearly to zero: the hydraulic
#: closure is singular at q = 0 (stroke times -> infinity).  The phase keeps turning at f(0.1 L/s).
OSCILLATOR_MIN_FLOW = 1e-4


def effective_flow(flow: Any) -> tuple[Any, Any]:
    """``(q_eff, gate)``: the flow the tool's formulas see and the torque gate in [0, 1].

    ``q_eff = max(q, OSCILLATOR_MIN_FLOW)``; ``gate = min(max(q, 0) / OSCILLATOR_MIN_FLOW, 1)``.
    Works on floats and CasADi symbols.
    """
    if isinstance(flow, (float, int, np.floating, np.integer)):
        q = float(flow)
        return max(q, OSCILLATOR_MIN_FLOW), min(max(q, 0.0) / OSCILLATOR_MIN_FLOW, 1.0)
    return ca.fmax(flow, OSCILLATOR_MIN_FLOW), ca.fmin(ca.fmax(flow, 0.0) / OSCILLATOR_MIN_FLOW, 1.0)


# ------------------------------------------------------------------------------------------------
# Scaled tool
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScaledTool:
    """``base`` with every impulse multiplied by ``scale`` (timing and pulse widths unchanged).

    A bigger tool of the same design at the same flow: ``scale`` times the impulse and the peak
    torque.  Implements the tool interface the plant uses (``train_terms``, ``cycle``,
    ``cycle_lps``).
    """

    base: Any
    scale: float

    def __post_init__(self) -> None:
        if not (isinstance(self.scale, (int, float)) and math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale = {self.scale!r}: must be finite and > 0")

    def train_terms(self, flow: Any) -> dict:
        d = dict(self.base.train_terms(flow))
        d["impulses"] = [self.scale * h for h in d["impulses"]]
        return d

    def cycle(self, flow: float):
        from .oscillator import ImpactTrain, _train_fields
        c = self.base.cycle(flow)
        return ImpactTrain(**_train_fields(c.flow, c.period, c.impact_times, self.scale * np.asarray(c.impulses),
                                           c.contact_durations, c.pressure_drop))

    def cycle_lps(self, flow_lps: float):
        return self.cycle(flow_lps * 1e-3)


# ------------------------------------------------------------------------------------------------
# Averaged model
# ------------------------------------------------------------------------------------------------
#: SDIRK steps per pulse, and geometric steps from a pulse's end to the next onset.
PULSE_STEPS = 8
GAP_STEPS = 10
GAP_RATIO = 1.6
_GAMMA = 1.0 - 1.0 / math.sqrt(2.0)   # L-stable two-stage SDIRK of order 2


def _cycle_grid(tool: Any, q: Any):
    """Step lengths [s] over one cycle, refined over each pulse, with the pulse torque [N m].

    Returns a list of ``(h, tau_stage1, tau_end, is_node_in_pulse)`` per step: the half-sine torque
    at the SDIRK stage times ``t + gamma h`` and ``t + h``.  The first node is the onset of the
    first pulse, the last one a period later.
    """
    d = tool.train_terms(q)
    period = d["period"]
    onsets, widths, imps = d["impact_times"], d["widths"], d["impulses"]
    n = len(onsets)
    steps = []
    weights = [GAP_RATIO ** i for i in range(GAP_STEPS)]
    total = sum(weights)
    for j in range(n):
        onset, width, imp = onsets[j], widths[j], imps[j]
        nxt = onsets[j + 1] if j + 1 < n else onsets[0] + period
        amp = 0.5 * math.pi * imp / width
        hp = width / PULSE_STEPS
        hg = [(nxt - onset - width) * weights[i] / total for i in range(GAP_STEPS)]
        for i in range(PULSE_STEPS):
            u1 = (i + _GAMMA) / PULSE_STEPS
            u2 = (i + 1.0) / PULSE_STEPS
            tau2 = amp * math.sin(math.pi * u2) if i + 1 < PULSE_STEPS else 0.0 * amp
            steps.append((hp, amp * math.sin(math.pi * u1), tau2, True))
        for i in range(GAP_STEPS):
            steps.append((hg[i], 0.0, 0.0, False))
    return steps


def _mm(a, b):
    return [[a[0][0] * b[0][0] + a[0][1] * b[1][0], a[0][0] * b[0][1] + a[0][1] * b[1][1]],
            [a[1][0] * b[0][0] + a[1][1] * b[1][0], a[1][0] * b[0][1] + a[1][1] * b[1][1]]]


def _mv(a, v):
    return [a[0][0] * v[0] + a[0][1] * v[1], a[1][0] * v[0] + a[1][1] * v[1]]


def dither_waveform(tool: Any, flow: Any, inertia: Any, stiffness: Any, damping: Any):
    """Periodic bit-speed dither ``v`` [rad/s] of the bit on its link over one cycle.

    Solves ``J d'' + c d' + k d = T_osc(t)`` in periodic steady state with an L-stable two-stage
    SDIRK method (order 2; no ringing of the stiff mode c/J even on long gap steps) on the
    pulse-refined grid of :func:`_cycle_grid`.  All arguments may be floats or CasADi SX.

    Returns ``(h, v, in_pulse)``: step lengths [s] (n), the dither at the n + 1 nodes (first ==
    last) and, per node, whether it lies inside a pulse (or at its end).
    """
    steps = _cycle_grid(tool, flow)
    J, k, c = inertia, stiffness, damping
    A = [[0.0, 1.0], [-k / J, -c / J]]
    g = _GAMMA
    maps = []
    cache: dict = {}
    for h, tau1, tau2, _ in steps:
        key = (id(h), h) if isinstance(h, float) else id(h)
        if key in cache:
            M, K1, Nb = cache[key]
            f1 = [Nb[0] * tau1, Nb[1] * tau1]
            K1f1 = _mv(K1, f1)
            s1, s2 = h * (1.0 - g), h * g
            f = [s1 * f1[i] + s2 * ((1.0 - g) * h * K1f1[i] + Nb[i] * tau2) for i in range(2)]
            maps.append((M, f))
            continue
        # N = (I - g h A)^-1
        m11, m12, m21, m22 = 1.0, -g * h, g * h * k / J, 1.0 + g * h * c / J
        det = m11 * m22 - m12 * m21
        N = [[m22 / det, -m12 / det], [-m21 / det, m11 / det]]
        K1 = _mm(N, A)
        Nb = [N[0][1] / J, N[1][1] / J]                     # N b, b = [0, 1/J]
        f1 = [Nb[0] * tau1, Nb[1] * tau1]
        K1K1 = _mm(K1, K1)
        s1, s2 = h * (1.0 - g), h * g
        M = [[1.0 + (s1 + s2) * K1[0][0] + s2 * (1.0 - g) * h * K1K1[0][0],
              (s1 + s2) * K1[0][1] + s2 * (1.0 - g) * h * K1K1[0][1]],
             [(s1 + s2) * K1[1][0] + s2 * (1.0 - g) * h * K1K1[1][0],
              1.0 + (s1 + s2) * K1[1][1] + s2 * (1.0 - g) * h * K1K1[1][1]]]
        K1f1 = _mv(K1, f1)
        f = [s1 * f1[i] + s2 * ((1.0 - g) * h * K1f1[i] + Nb[i] * tau2) for i in range(2)]
        cache[key] = (M, K1, Nb)
        maps.append((M, f))
    # affine map over the cycle, x_N = Phi x_0 + G; periodic: (I - Phi) x0 = G
    Phi = [[1.0, 0.0], [0.0, 1.0]]
    G = [0.0, 0.0]
    for M, f in maps:
        Phi = _mm(M, Phi)
        MG = _mv(M, G)
        G = [MG[0] + f[0], MG[1] + f[1]]
    q11, q12, q21, q22 = 1.0 - Phi[0][0], -Phi[0][1], -Phi[1][0], 1.0 - Phi[1][1]
    det = q11 * q22 - q12 * q21
    x = [(q22 * G[0] - q12 * G[1]) / det, (-q21 * G[0] + q11 * G[1]) / det]
    v = [x[1]]
    for M, f in maps:
        Mx = _mv(M, x)
        x = [Mx[0] + f[0], Mx[1] + f[1]]
        v.append(x[1])
    # per node: inside a pulse or at its end
    in_pulse = [True] + [bool(st[3]) for st in steps]
    return [st[0] for st in steps], v, in_pulse


def _cycle_mean(h_list, values, period):
    total = 0.0
    for i, h in enumerate(h_list):
        total = total + 0.5 * h * (values[i] + values[i + 1])
    return total / period


def _smooth_peak(h_list, v, period):
    """Smooth amplitude of the dither: the 8-norm of |v| over the grid nodes, (mean v^8)^(1/8).

    The nodes crowd around the pulses, so this is close to the peak of the (spiky) dither
    (0.6-0.8 of it), where a time-weighted RMS would be ten times smaller.  Smooth in everything.
    """
    m8 = sum(vi ** 8 for vi in v) / len(v)
    return (m8 + 1e-48) ** 0.125 + 1e-9


def averaged_bit_torque_expr(law: str, bit_speed: Any, P: Any, flow: Any, tool: Any) -> Any:
    """Bit-rock torque [N m] averaged over the impact-induced bit-speed dither (CasADi SX).

    ``T_avg(w, q) = T(w) + sum_i omega_i [T(w + s_i v_i) - T(w) - T'(w) s_i v_i]``:

    * ``v_i`` -- the periodic dither of the bit on the link alone at the nodes of the
      pulse-refined grid (:func:`dither_waveform` with the link damping c);
    * ``s_i = c / (c + secant_i)`` -- the law holds the dither back: ``secant_i`` is the law's
      secant slope over ``w +- |v_i|`` (an equivalent damping per node, floored smoothly at -0.9 c),
      so a small dither against a steep law (Stribeck's static friction, Tucker-Wang's tanh near
      0) is suppressed, while a pulse that overcomes the law keeps its amplitude;
    * ``omega_i`` -- trapezoidal weights of the cycle mean; the ``T'(w) s_i v_i`` term re-centres
      the scaled dither on zero mean (the twist is periodic) to first order.

    Parameters
    ----------
    law : "tucker-wang" or "stribeck"
    bit_speed : casadi SX, slow bit speed w_bar [rad/s]
    P : mapping parameter name -> symbol (needs the law's constants, ``bit_inertia``,
        ``tool_stiffness``, ``tool_damping``)
    flow : casadi SX, flow [m^3/s] (None: the plain law)
    tool : the oscillator (OscillatorGeometry, DataSheetOscillator, ScaledTool)
    """
    from .bitrock import bit_rock_torque
    if flow is None:
        return bit_rock_torque(law, bit_speed, P)
    q_eff, gate = effective_flow(flow)
    gated = _Gated(tool, gate)
    J, k, c = P["bit_inertia"], P["tool_stiffness"], P["tool_damping"]
    period = tool.train_terms(q_eff)["period"]
    h, v, _ = dither_waveform(gated, q_eff, J, k, c)
    a = _smooth_peak(h, v, period)
    T0, T1 = _law_and_slope(law, bit_speed, P)
    excess = []
    for vi in v:
        ai = (vi * vi + (1e-3 * a) ** 2) ** 0.5
        secant = (bit_rock_torque(law, bit_speed + ai, P) - bit_rock_torque(law, bit_speed - ai, P)) / (2.0 * ai)
        sv = c / (c + _softplus_floor(secant, c)) * vi
        excess.append(bit_rock_torque(law, bit_speed + sv, P) - T0 - T1 * sv)
    return T0 + _cycle_mean(h, excess, period)


def _law_and_slope(law: str, w: Any, P: Any):
    """T and dT/dw of the law at ``w`` (CasADi SX)."""
    from .bitrock import bit_rock_torque
    x = ca.SX.sym("w_slope")
    T = bit_rock_torque(law, x, P)
    return bit_rock_torque(law, w, P), ca.substitute(ca.jacobian(T, x), x, w)


def _softplus_floor(secant: Any, c: Any) -> Any:
    """The law's secant slope, floored smoothly at -0.9 c so that c_eq stays > 0.1 c."""
    lo = -0.9 * c
    x = secant - lo
    width = 0.05 * c
    return lo + width * ca.log1p(ca.exp(-ca.fabs(x) / width)) + ca.fmax(x, 0.0) if not isinstance(
        secant, float) else lo + width * math.log1p(math.exp(-abs(x) / width)) + max(x, 0.0)


class _Gated:
    """A tool whose impulses are multiplied by ``gate`` (the low-flow fade of the plant)."""

    def __init__(self, tool: Any, gate: Any):
        self.tool, self.gate = tool, gate

    def train_terms(self, flow: Any) -> dict:
        d = dict(self.tool.train_terms(flow))
        d["impulses"] = [self.gate * h for h in d["impulses"]]
        return d


_AVG_CACHE: dict = {}


def averaged_bit_torque(law: str, bit_speed, params, flow: float, tool: Any) -> np.ndarray:
    """Numeric twin of :func:`averaged_bit_torque_expr`: averaged torque [N m] at bit speeds [rad/s].

    ``params`` is a PlantParameters or a name -> value mapping; ``flow`` in m^3/s.
    """
    values = params.as_dict() if hasattr(params, "as_dict") else dict(params)
    key = (law, id(tool))
    if key not in _AVG_CACHE:
        w = ca.SX.sym("w")
        q = ca.SX.sym("q")
        names = sorted(values)
        syms = {n: ca.SX.sym(n) for n in names}
        expr = averaged_bit_torque_expr(law, w, syms, q, tool)
        _AVG_CACHE[key] = (ca.Function("avg", [w, q, ca.vertcat(*[syms[n] for n in names])], [expr]), names, tool)
    fn, names, _ = _AVG_CACHE[key]
    pv = np.array([values[n] for n in names], float)
    speeds = np.atleast_1d(np.asarray(bit_speed, float))
    out = np.asarray(fn(speeds[None, :], float(flow), pv[:, None])).ravel()
    return out if np.ndim(bit_speed) else float(out[0])

