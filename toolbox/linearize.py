"""Exact linearisation of the CasADi plant about a steady drilling equilibrium.

``linearize(model, params, inputs=[...], outputs=[...])`` finds the equilibrium
(:func:`toolbox.operating_point.find_equilibrium`), evaluates the exact CasADi
Jacobians ``A = df/dx, B = df/du, C = dh/dx, D = dh/du`` there and returns a
:class:`LinearModel` holding a ``control.StateSpace`` whose states, inputs and
outputs carry the model's signal names (python-control ``states=``,
``inputs=``, ``outputs=``), so ``sys['bit_speed', 'top_drive_speed']`` and
``control.interconnect`` work by name.

Decisions (see also ``docs/linear-design.md``):

* **Cyclic angles are dropped.**  ``bit_angle`` (``bha_angle``) is a pure
  integrator of the bit speed.  With ``eccentricity = 0`` (what the lateral
  equilibrium uses, see :mod:`toolbox.operating_point`) nothing depends on it:
  its column of A and C is exactly zero, so it only adds an uncontrollable
  pole at 0 and is removed.  If a column is not zero the state is kept and a
  note says so (``drop_cyclic=False`` keeps it always).
* **Lateral poles are undamped.**  The fluid drag ``c_h |v| v`` is quadratic:
  its linear damping at ``v = 0`` is zero, so the lateral block about the
  centred sag is a pair of conjugate poles on the imaginary axis at Eq. 13's
  frequency (3.98 Hz at 220 kN).  Stability statements use the torsional
  poles (see :mod:`toolbox.stability`).
* **A disturbance torque at the bit** (``bit_torque_disturbance`` [N m],
  positive drives the bit forward) stands for the oscillator's torque.
  ``add_bit_torque=True`` (or naming it in ``inputs``) rebuilds the model with
  ``ModelConfig(disturbance_input=True)``.  With a model object that lacks the
  input (an older model.py), the column ``e_bit_speed / J_bit`` is appended
  from the model structure instead (``J_bit`` = bit inertia with a bit DOF,
  else the bottom node's inertia: ``I_m`` for N = 1, ``I_pipe/(2N) + I_BHA``
  for N > 1); a test checks both agree.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Sequence

import casadi as ca
import control
import numpy as np

from .model import ModelConfig, SymbolicModel
from .operating_point import Equilibrium, find_equilibrium, model_for
from .parameters import PlantParameters

__all__ = ["LinearModel", "linearize", "plant_nlsys", "finite_difference_jacobians", "bit_torque_slope",
           "pendulum_poles", "BIT_TORQUE_INPUT", "bit_inertia"]

#: Name of the external torque input at the bit [N m].
BIT_TORQUE_INPUT = "bit_torque_disturbance"


@dataclass(frozen=True)
class LinearModel:
    """A linear plant about an equilibrium.

    Attributes
    ----------
    sys : control.StateSpace
        ``x' = A x + B u, y = C x + D u`` in deviations from the equilibrium; signal names
        as in the CasADi model.
    equilibrium : Equilibrium
        Where it was linearised (full nonlinear state, input, output, parameters).
    state_units, input_units, output_units : tuple of str
        SI units of the (kept) states, the selected inputs and outputs.
    dropped_states : tuple of str
        Cyclic states removed (pure integrators nothing depends on).
    notes : tuple of str
        Modelling decisions (lateral equilibrium, disturbance input workaround, ...).
    """

    sys: control.StateSpace
    equilibrium: Equilibrium = field(repr=False)
    state_units: tuple[str, ...]
    input_units: tuple[str, ...]
    output_units: tuple[str, ...]
    dropped_states: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    @property
    def A(self) -> np.ndarray:
        """State matrix, shape (nx, nx)."""
        return np.asarray(self.sys.A)

    @property
    def B(self) -> np.ndarray:
        """Input matrix, shape (nx, nu)."""
        return np.asarray(self.sys.B)

    @property
    def C(self) -> np.ndarray:
        """Output matrix, shape (ny, nx)."""
        return np.asarray(self.sys.C)

    @property
    def D(self) -> np.ndarray:
        """Feedthrough matrix, shape (ny, nu)."""
        return np.asarray(self.sys.D)

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(self.sys.state_labels)

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(self.sys.input_labels)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(self.sys.output_labels)

    def poles(self) -> np.ndarray:
        """Eigenvalues of A [1/s], sorted by real part (largest first)."""
        ev = np.linalg.eigvals(self.A) if self.A.size else np.zeros(0, complex)
        return ev[np.argsort(-ev.real, kind="stable")]

    def select(self, inputs: Sequence[str] | str | None = None,
               outputs: Sequence[str] | str | None = None) -> "LinearModel":
        """The same model restricted to some inputs and outputs (by name)."""
        inputs = _names(inputs, self.input_names, "input")
        outputs = _names(outputs, self.output_names, "output")
        ii = [self.input_names.index(n) for n in inputs]
        oo = [self.output_names.index(n) for n in outputs]
        sys = control.ss(self.A, self.B[:, ii], self.C[oo, :], self.D[np.ix_(oo, ii)],
                         states=list(self.state_names), inputs=list(inputs), outputs=list(outputs),
                         name=self.sys.name)
        return LinearModel(sys, self.equilibrium, self.state_units,
                           tuple(self.input_units[i] for i in ii), tuple(self.output_units[o] for o in oo),
                           self.dropped_states, self.notes)

    def operating_point(self) -> dict:
        """JSON-ready description of the equilibrium (see :meth:`Equilibrium.as_dict`)."""
        return self.equilibrium.as_dict()


def _names(chosen, known: Sequence[str], kind: str) -> list[str]:
    if chosen is None:
        return list(known)
    if isinstance(chosen, str):
        chosen = [s.strip() for s in chosen.split(",") if s.strip()]
    out = []
    for n in chosen:
        if n not in known:
            raise ValueError(f"unknown {kind} '{n}' (known: {', '.join(known)})")
        out.append(n)
    if not out:
        raise ValueError(f"no {kind}s selected (known: {', '.join(known)})")
    return out


def bit_inertia(model: SymbolicModel, params: PlantParameters) -> float:
    """Inertia [kg m^2] of the body the bit torque acts on (see module notes)."""
    cfg = model.config
    if cfg.bit_dof:
        return float(params["bit_inertia"])
    N = cfg.string_elements
    if N == 1:
        return float(params["string_inertia"])
    return float(params.drill_string.pipe_inertia / (2 * N) + params["bha_inertia"])


def linearize(model: SymbolicModel | ModelConfig | None, params: PlantParameters, *,
              inputs: Sequence[str] | str | None = None, outputs: Sequence[str] | str | None = None,
              wob: float | None = None, speed: float | None = None, flow: float | None = None,
              add_bit_torque: bool = False, drop_cyclic: bool = True,
              equilibrium: Equilibrium | None = None) -> LinearModel:
    """Exact linear model about the steady drilling equilibrium.

    Parameters
    ----------
    model : SymbolicModel or ModelConfig or None
        The plant (``None``: torsion-only pendulum, ideal speed source).
    params : PlantParameters
    inputs, outputs : sequence of str or comma-separated str, optional
        Inputs and outputs to keep, by name (default all of the model's inputs and
        outputs; with ``add_bit_torque`` also ``bit_torque_disturbance``).
    wob, speed, flow : float, optional
        Operating point overrides [N, rad/s, m^3/s].
    add_bit_torque : bool
        Provide the input ``bit_torque_disturbance`` [N m] (module notes).
    drop_cyclic : bool
        Remove cyclic angles nothing depends on.
    equilibrium : Equilibrium, optional
        Reuse an equilibrium already found (``wob``/``speed``/``flow`` are then ignored).

    Returns
    -------
    LinearModel
    """
    model = model_for(model)
    wants_torque = add_bit_torque or (inputs is not None and BIT_TORQUE_INPUT in _as_list(inputs))
    if wants_torque and BIT_TORQUE_INPUT not in model.input_names and equilibrium is None \
            and "disturbance_input" in {f.name for f in dataclasses.fields(ModelConfig)}:
        model = model_for(dataclasses.replace(model.config, disturbance_input=True))
    eq = equilibrium or find_equilibrium(model, params, wob=wob, speed=speed, flow=flow)
    A, B, C, D = (np.asarray(M, float) for M in model.jacobian_functions()(eq.x, eq.u, eq.p))
    in_names = list(model.input_names)
    in_units = list(model.input_units)
    notes = list(eq.notes)
    if wants_torque and BIT_TORQUE_INPUT not in in_names:
        col = np.zeros((model.nx, 1))
        col[model.state_index("bit_speed"), 0] = 1.0 / bit_inertia(model, eq.params)
        B = np.hstack([B, col])
        D = np.hstack([D, _bit_torque_feedthrough(model)])
        in_names.append(BIT_TORQUE_INPUT)
        in_units.append("N m")
        notes.append("bit_torque_disturbance built from the model structure (1/J_bit on bit_speed); "
                     "the model has no such input yet")

    keep = list(range(model.nx))
    dropped = []
    if drop_cyclic:
        for name in eq.cyclic_states:
            i = model.state_index(name)
            if np.all(A[:, i] == 0.0) and np.all(C[:, i] == 0.0):
                keep.remove(i)
                dropped.append(name)
            else:
                notes.append(f"cyclic state '{name}' kept: A or C depends on it (pure integrator, pole at 0)")
    A = A[np.ix_(keep, keep)]
    B = B[keep, :]
    C = C[:, keep]
    state_names = [model.state_names[i] for i in keep]
    state_units = tuple(model.state_units[i] for i in keep)
    sys = control.ss(A, B, C, D, states=state_names, inputs=in_names, outputs=list(model.output_names),
                     name=model.name)
    lin = LinearModel(sys, eq, state_units, tuple(in_units), tuple(model.output_units), tuple(dropped),
                      tuple(notes))
    if inputs is None and outputs is None:
        return lin
    return lin.select(inputs, outputs)


def _as_list(names) -> list[str]:
    if isinstance(names, str):
        return [s.strip() for s in names.split(",")]
    return list(names)


def _bit_torque_feedthrough(model: SymbolicModel) -> np.ndarray:
    """D column of the disturbance: outputs that contain the bit torque itself see none of it,
    except ``bit_torque``'s own definition (T_bit(phi')) which does not include the disturbance."""
    return np.zeros((model.ny, 1))


def plant_nlsys(model: SymbolicModel | ModelConfig | None, params: PlantParameters,
                name: str | None = None) -> control.NonlinearIOSystem:
    """The CasADi right-hand side wrapped as a python-control ``NonlinearIOSystem``.

    ``updfcn(t, x, u, params) = f(x, u, p)`` and ``outfcn = h(x, u, p)`` with the
    model's signal names; usable with ``control.linearize``, ``control.input_output_response``
    and ``control.find_operating_point``.
    """
    model = model_for(model)
    f, h = model.ode_function(), model.output_function()
    p = model.parameter_vector(params)

    def upd(t, x, u, _params):
        return np.asarray(f(x, u, p), float).ravel()

    def out(t, x, u, _params):
        return np.asarray(h(x, u, p), float).ravel()

    return control.nlsys(upd, out, states=list(model.state_names), inputs=list(model.input_names),
                         outputs=list(model.output_names), name=name or model.name)


def finite_difference_jacobians(model: SymbolicModel, x: np.ndarray, u: np.ndarray, p: np.ndarray,
                                rel_step: float = 1e-6, lateral_step: float = 1e-13) -> tuple[np.ndarray, ...]:
    """Central-difference ``(A, B, C, D)`` of f and h at ``(x, u)``.

    Steps are ``rel_step * max(|v|, 1)``, except for the lateral states (x, y, vx, vy),
    which use ``lateral_step`` [m, m/s]: the model regularises r and |v| at 1e-9 and the
    centred equilibrium sits at r ~ 1.6e-9 m, so a larger step differentiates across
    the regularised kinks instead of at the point.
    """
    f, h = model.ode_function(), model.output_function()

    def ev(fun, xx, uu):
        return np.asarray(fun(xx, uu, p), float).ravel()

    def jac(fun, var, which):
        base = np.asarray(var, float)
        cols = []
        lateral = {"x", "y", "vx", "vy"}
        for i in range(base.size):
            step = rel_step * max(abs(base[i]), 1.0)
            if which == "x" and model.state_names[i] in lateral:
                step = lateral_step
            plus, minus = base.copy(), base.copy()
            plus[i] += step
            minus[i] -= step
            if which == "x":
                cols.append((ev(fun, plus, u) - ev(fun, minus, u)) / (2 * step))
            else:
                cols.append((ev(fun, x, plus) - ev(fun, x, minus)) / (2 * step))
        return np.column_stack(cols) if cols else np.zeros((ev(fun, x, u).size, 0))

    return jac(f, x, "x"), jac(f, u, "u"), jac(h, x, "x"), jac(h, u, "u")


def bit_torque_slope(params: PlantParameters, speed: float, law: str = "tucker-wang") -> float:
    """dT_bit/dphi' [N m s/rad] at bit speed ``speed`` [rad/s] (exact, CasADi)."""
    from .bitrock import bit_rock_torque
    w = ca.SX.sym("w")
    P = params.as_dict()
    d = ca.Function("d", [w], [ca.jacobian(bit_rock_torque(law, w, P), w)])
    return float(d(float(speed)))


def pendulum_poles(params: PlantParameters, speed: float | None = None, law: str = "tucker-wang") -> np.ndarray:
    """Roots of ``I_m s^2 + (c_t + dT_bit/dphi') s + k_t`` [1/s] (the torsional pendulum)."""
    speed = params["surface_speed"] if speed is None else speed
    c = params["torsional_damping"] + bit_torque_slope(params, speed, law)
    return np.roots([params["string_inertia"], c, params["torsional_stiffness"]])
