"""Design models: the reduced torsional models a designer derives from a design basis (never the truth).

A :class:`~toolbox.design_basis.DesignBasis` holds the engineer's nominal parameters and, where they
have it, the string's description from its sections.  This module reduces that description to a model
the one builder (:func:`toolbox.model.build_model`) can build and a controller can afford to predict
with, and describes any model (design or plant) by the same characteristic quantities so the two can
be set side by side (docs/robustness.md, "Design models").

Two reductions:

* :func:`fitted_pendulum` -- the seed-001 pendulum structure (``string_elements = 1``) fitted to the
  basis string: the static stiffness is the sections' series stiffness ``1 / sum(L / (G J))``; the
  inertia ``I = k / omega_1^2`` puts the pendulum's undamped mode on the string's first torsional mode
  (top held, bit free; ``omega_1`` of the discretised string); the BHA inertia is the rigid sections';
  the damping ``c = 2 zeta_1 sqrt(k I)`` gives the pendulum the first mode's damping ratio ``zeta_1``
  (material plus mud drag, projected on the undamped mode shape).
* :func:`coarse_string` -- the uniform N-element string of the builder (``string_elements = N``) with the
  basis string's pipe inertia, BHA inertia and series stiffness, and Rayleigh coefficients that give its
  first mode the string's material (stiffness-proportional) and mud (mass-proportional) damping ratios.

Both can carry the basis string's along-string contact friction (``friction=True``; not the default,
which measured worse: docs/robustness.md): the field plant's soft-string normal forces of the nominal
parameters, each row's friction handed to the two model nodes that bracket it along the compliance
(``ModelConfig(lumped_friction=...)``, :func:`toolbox.drillstring.lumped_friction`), so that in steady
rotation the model has the string's surface torque and its twist at every model node.

Without a string in the basis the design model is the pendulum of the basis' lumped parameters.
The steady, absolute part of the mud drag (and the friction where a model does not carry it) is not in
the model: the estimators carry a torque state for it (controllers/estimation.py).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .design_basis import DesignBasis
from .drillstring import chain_modes, chain_stiffness, lumped_friction, string_chain
from .model import ModelConfig, build_model, model_name
from .parameters import PlantParameters

__all__ = ["DesignModel", "fitted_pendulum", "coarse_string", "design_model", "model_equivalents", "node_friction_capacity",
           "describe_model", "mismatch", "same_prediction_model", "DESIGN_MODELS", "TORSIONAL_PARAMETERS"]

#: The design models by name (``string_elements = 1``: the fitted pendulum, ``> 1``: the coarse string).
DESIGN_MODELS = ("fitted-pendulum", "coarse-string")

#: The flat parameters that shape the torsional dynamics and the bit of a lumped (pendulum, N-element) model.
TORSIONAL_PARAMETERS = ("string_inertia", "torsional_stiffness", "torsional_damping", "bha_inertia",
                        "rayleigh_inertia", "rayleigh_stiffness")
#: ... and of every model: the bit-rock law, the load, the top drive.
_SHARED_PARAMETERS = ("b0", "b1", "b2", "b3", "stribeck_static", "stribeck_kinetic", "stribeck_velocity",
                      "stribeck_regularisation", "wob", "top_drive_inertia", "motor_torque_limit",
                      "speed_loop_gain", "speed_loop_integral_gain")
#: ... and of a field string (its elements come from the sections, not from the lumped entries).
_FIELD_PARAMETERS = ("friction_factor_cased", "friction_factor_open_hole", "static_friction_ratio",
                     "string_stribeck_velocity", "string_friction_velocity", "material_damping_ratio",
                     "mud_viscosity", "rate_of_penetration")
#: ... and of a lumped string that carries a field string's contact friction (``lumped_friction``).
_FRICTION_PARAMETERS = ("friction_factor_cased", "friction_factor_open_hole", "static_friction_ratio",
                        "string_stribeck_velocity", "string_friction_velocity", "rate_of_penetration")


@dataclass(frozen=True)
class DesignModel:
    """A model a strategy predicts with, derived from its design basis.

    Attributes
    ----------
    name : str
        ``"fitted-pendulum"`` or ``"coarse-string-N<n>"``.
    config : ModelConfig
        The torsional structure (``coupling = "none"``, ``string_elements``, ``bit_rock``) with the
        strategy's top drive.
    params : PlantParameters
        The design parameters the model is built with [SI].
    derivation : str
        How the model follows from the basis, in one paragraph.
    basis : str
        Where the basis came from (``DesignBasis.source``) and its string.
    """

    name: str
    config: ModelConfig
    params: PlantParameters
    derivation: str
    basis: str

    def describe(self) -> dict:
        """JSON-ready: name, configuration, number of states, derivation, basis, characteristic quantities."""
        return {"name": self.name, **describe_model(self.config, self.params), "derivation": self.derivation,
                "basis": self.basis}


# ------------------------------------------------------------------------------------------------
# Chains: the torsional string of any model as springs, inertias and dampers (top held)
# ------------------------------------------------------------------------------------------------
def uniform_chain(params: PlantParameters, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The builder's uniform N-element string of lumped parameters: ``(stiffness, node_inertia, C)``.

    ``N = 1``: the pendulum (``k_t``, ``I_m``, ``c_t``).  ``N > 1``: springs ``N k_t``, nodes ``I_pipe / N``
    (the bottom ``I_pipe / (2N) + I_BHA``), Rayleigh damping ``s (a M + b K)`` scaled to ``c_t``
    (toolbox/model.py, ``add_string``); with the top held both parts act on the node speeds alone.
    """
    k_t, c_t = params["torsional_stiffness"], params["torsional_damping"]
    if n == 1:
        return np.array([k_t]), np.array([params["string_inertia"]]), np.array([[c_t]])
    I_b = params["bha_inertia"]
    I_p = 3.0 * (params["string_inertia"] - I_b)
    k = np.full(n, n * k_t)
    m = np.full(n, I_p / n)
    m[-1] = I_p / (2 * n) + I_b
    a, b = params["rayleigh_inertia"], params["rayleigh_stiffness"]
    scale = c_t / (a * params["string_inertia"] + b * k_t)
    return k, m, scale * (a * np.diag(m) + b * chain_stiffness(k))


def _series(k: np.ndarray) -> float:
    return float(1.0 / np.sum(1.0 / np.asarray(k, float)))


def model_equivalents(config: ModelConfig, params: PlantParameters) -> dict:
    """The characteristic quantities of a model's torsional string (top held, bit free), SI.

    ``static_stiffness_Nm_per_rad`` (the elements in series), ``pipe_inertia_kg_m2``, ``bha_inertia_kg_m2``
    (the pendulum: ``I_m`` and no split), ``first_mode_period_s``, ``first_mode_damping_ratio``,
    ``second_mode_period_s`` (``None`` for the pendulum).
    """
    if config.string is not None:
        k, m, C_mat, C_mud = string_chain(config.string, params)
        C = C_mat + C_mud
        el = config.string.discretise()
        pipe, bha = el.pipe_inertia, el.bha_inertia
    else:
        k, m, C = uniform_chain(params, config.string_elements)
        bha = params["bha_inertia"] if config.string_elements > 1 else None
        pipe = 3.0 * (params["string_inertia"] - params["bha_inertia"]) if config.string_elements > 1 else None
    omega, zeta, _ = chain_modes(k, m, C)
    return {"static_stiffness_Nm_per_rad": _series(k), "string_inertia_kg_m2": float(np.sum(m)) if len(m) == 1 else None,
            "pipe_inertia_kg_m2": pipe, "bha_inertia_kg_m2": bha,
            "first_mode_period_s": 2 * math.pi / float(omega[0]), "first_mode_damping_ratio": float(zeta[0]),
            "second_mode_period_s": 2 * math.pi / float(omega[1]) if len(omega) > 1 else None}


def _used_parameters(config: ModelConfig) -> tuple[str, ...]:
    if config.string is not None:
        return _SHARED_PARAMETERS + _FIELD_PARAMETERS
    return _SHARED_PARAMETERS + TORSIONAL_PARAMETERS + (_FRICTION_PARAMETERS if config.lumped_friction else ())


_STATES: dict = {}


def _n_states(config: ModelConfig) -> int:
    """States of the model the builder makes of ``config`` (cached; a field string's from its elements)."""
    if config.string is not None:
        # twists and speeds of the elements, the top drive's speed (and the loop's integral), the lateral
        # BHA (angle, x, y, vx, vy), the bit below the tool and the oscillator's phase
        n = 2 * config.string.discretise().n_elements + {"speed": 0, "torque": 1, "speed-loop": 2}[config.top_drive]
        return n + 5 * config.lateral + 2 * config.bit_dof + (config.oscillator == "pulses")
    key = dataclasses.replace(config, string=None)
    if key not in _STATES:
        _STATES[key] = build_model(key if key.oscillator != "tabulated" else dataclasses.replace(key, oscillator="off")).nx
    return _STATES[key]


def describe_model(config: ModelConfig, params: PlantParameters, n_states: int | None = None) -> dict:
    """JSON-ready: ``configuration`` (the builder's model name), ``n_states``, the string, the equivalents."""
    return {"configuration": model_name(config), "n_states": int(n_states if n_states is not None else _n_states(config)),
            "string": None if config.string is None else config.string.name,
            "string_elements": config.string.discretise().n_elements if config.string is not None else
            config.string_elements,
            "friction_string": None if config.lumped_friction is None else config.lumped_friction.string,
            "bit_rock": config.bit_rock, "equivalents": model_equivalents(config, params)}


def mismatch(design: tuple[ModelConfig, PlantParameters], plant: tuple[ModelConfig, PlantParameters],
             rtol: float = 1e-9) -> tuple[dict, dict]:
    """The quantities in which a design model and a plant differ: ``(design values, plant values)``, same keys.

    The keys are the characteristic quantities (:func:`model_equivalents`) and the flat parameters both
    models use (the lumped string entries only where neither model is a field string).
    """
    (dc, dp), (pc, pp) = design, plant
    d_eq, p_eq = model_equivalents(dc, dp), model_equivalents(pc, pp)
    dvals, pvals = {}, {}
    for key in d_eq:
        a, b = d_eq[key], p_eq[key]
        if a is None and b is None:
            continue
        if a is None or b is None or not math.isclose(a, b, rel_tol=rtol, abs_tol=0.0):
            dvals[key], pvals[key] = a, b
    names = [n for n in _used_parameters(dc) if n in _used_parameters(pc)]
    for name in names:
        a, b = float(dp[name]), float(pp[name])
        if not math.isclose(a, b, rel_tol=rtol, abs_tol=1e-300):
            dvals[name], pvals[name] = a, b
    return dvals, pvals


def same_prediction_model(design: tuple[ModelConfig, PlantParameters],
                          plant: tuple[ModelConfig, PlantParameters]) -> bool:
    """True when a design model is the plant itself (the inverse crime): the same torsional structure (string,
    elements, bit-rock law) and the same values of every parameter both use."""
    (dc, dp), (pc, pp) = design, plant
    same_structure = (dc.string is None) == (pc.string is None) and (
        dc.string_elements == pc.string_elements if dc.string is None else dc.string == pc.string) \
        and dc.bit_rock == pc.bit_rock and dc.lumped_friction == pc.lumped_friction
    if not same_structure:
        return False
    return all(float(dp[n]) == float(pp[n]) for n in _used_parameters(dc))


# ------------------------------------------------------------------------------------------------
# The reductions
# ------------------------------------------------------------------------------------------------
def _basis_text(basis: DesignBasis) -> str:
    s = basis.string
    return basis.source + ("" if s is None else f"; string '{s.name}' ({s.length:.0f} m, {len(s.sections)} sections)")


def _string_modes(basis: DesignBasis):
    """The basis string's series stiffness, first mode [rad/s], its damping ratios (material, mud) and inertias."""
    k, m, C_mat, C_mud = string_chain(basis.string, basis.params)
    omega, zeta_mat, shapes = chain_modes(k, m, C_mat)
    _, zeta_mud, _ = chain_modes(k, m, C_mud)
    el = basis.string.discretise()
    return _series(k), float(omega[0]), float(zeta_mat[0]), float(zeta_mud[0]), el


def node_friction_capacity(config: ModelConfig, params: PlantParameters) -> np.ndarray:
    """The kinetic contact-friction torque ``(mu_cased N_cased + mu_open N_open) r`` [N m] a model's lumped friction
    puts on each of its nodes (node 0 the top drive), shape (N + 1,); zeros without one.  At a speed past the Stribeck
    drop each node's friction tends to it."""
    out = np.zeros(config.string_elements + 1)
    for j, r, cased, open_hole in (config.lumped_friction.groups if config.lumped_friction else ()):
        out[j] += (params["friction_factor_cased"] * cased + params["friction_factor_open_hole"] * open_hole) * r
    return out


def _with_friction(dm: DesignModel, basis: DesignBasis, friction: bool) -> DesignModel:
    """``dm`` carrying the basis string's contact friction when ``friction`` (and the basis string has any)."""
    if not friction:
        return dm
    if basis.string is None:
        raise ValueError("friction = True needs a design basis with a string (its well path and side forces)")
    lumped = lumped_friction(basis.string, basis.params, dm.config.string_elements)
    if not lumped.groups:            # a vertical well: no side force, no contact friction to carry
        return dm
    config = dataclasses.replace(dm.config, lumped_friction=lumped)
    cap = node_friction_capacity(config, dm.params)
    text = (f"; with the basis string's contact friction (soft string at the design WOB {basis.params['wob'] / 1e3:.4g} "
            f"kN, nominal friction factors), each row handed to the two nodes that bracket it along the compliance: "
            f"kinetic {cap.sum() / 1e3:.4g} kN m in all, per node (top drive first) "
            f"{', '.join(f'{c / 1e3:.3g}' for c in cap)} kN m")
    return dataclasses.replace(dm, name=dm.name + "-friction", derivation=dm.derivation + text, config=config)


def fitted_pendulum(basis: DesignBasis, bit_rock: str = "tucker-wang", top_drive: str = "speed-loop",
                    friction: bool = False) -> DesignModel:
    """The pendulum fitted to the basis string's first mode and static stiffness (module notes).

    Without a string: the pendulum of the basis' lumped parameters, as they are.  ``top_drive`` is the
    strategy's (the NMPC's speed loop, the EKF's torque input).  ``friction``: carry the basis string's
    contact friction (:func:`node_friction_capacity`; its share at the top on the top drive, the rest on the bit).
    """
    dm = _fitted_pendulum(basis, bit_rock, top_drive)
    return _with_friction(dm, basis, friction)


def _fitted_pendulum(basis: DesignBasis, bit_rock: str, top_drive: str) -> DesignModel:
    config = ModelConfig(coupling="none", bit_rock=bit_rock, string_elements=1, top_drive=top_drive)
    if basis.string is None:
        return DesignModel("fitted-pendulum", config, basis.params,
                           "the basis holds no string description: the pendulum of its lumped parameters "
                           "(string_inertia, torsional_stiffness, torsional_damping) as given", _basis_text(basis))
    k, w1, z_mat, z_mud, el = _string_modes(basis)
    inertia = k / w1**2
    zeta = z_mat + z_mud
    damping = 2.0 * zeta * math.sqrt(k * inertia)
    params = basis.params.replace(string_inertia=inertia, torsional_stiffness=k, torsional_damping=damping,
                                  bha_inertia=min(el.bha_inertia, 0.999 * inertia))
    text = (f"k = 1/sum(L/(G J)) = {k:.4g} N m/rad (the sections in series); I = k/omega_1^2 = {inertia:.4g} kg m^2 "
            f"with omega_1 = {w1:.4g} rad/s (period {2 * math.pi / w1:.4g} s), the first torsional mode of the "
            f"string discretised at {basis.string.element_length:g} m, top held; c = 2 zeta_1 sqrt(k I) = "
            f"{damping:.4g} N m s/rad with zeta_1 = {zeta:.4f} (material {z_mat:.4f} + mud {z_mud:.4f}, projected on "
            f"the undamped mode); Eq. 4 would give I_BHA + I_pipe/3 = {el.bha_inertia + el.pipe_inertia / 3:.4g} kg m^2")
    return DesignModel("fitted-pendulum", config, params, text, _basis_text(basis))


def coarse_string(basis: DesignBasis, n: int, bit_rock: str = "tucker-wang", top_drive: str = "speed-loop",
                  friction: bool = False) -> DesignModel:
    """The builder's uniform ``n``-element string with the basis string's inertias, stiffness and damping ratios.

    ``friction``: carry the basis string's contact friction on the nodes (:func:`node_friction_capacity`; a well
    without side forces has none to carry).  Not the default: on ``field-deviated-5km`` the NMPC and the EKF did
    worse with it, at 2-3 times the RTI cost (docs/robustness.md).
    """
    if not (isinstance(n, int) and n >= 2):
        raise ValueError(f"coarse_string: n = {n!r} elements: need an integer >= 2 (n = 1 is the fitted pendulum)")
    return _with_friction(_coarse_string(basis, n, bit_rock, top_drive), basis, friction)


def _coarse_string(basis: DesignBasis, n: int, bit_rock: str, top_drive: str) -> DesignModel:
    config = ModelConfig(coupling="none", bit_rock=bit_rock, string_elements=n, top_drive=top_drive)
    if basis.string is None:
        return DesignModel(f"coarse-string-N{n}", config, basis.params,
                           f"the basis holds no string description: the uniform {n}-element string of its lumped "
                           "parameters (I_pipe = 3 (I_m - I_BHA), Rayleigh damping scaled to c_t)", _basis_text(basis))
    k, w1, z_mat, z_mud, el = _string_modes(basis)
    inertia = el.bha_inertia + el.pipe_inertia / 3.0
    b = 2.0 * z_mat / w1                     # stiffness-proportional: zeta_mat on mode 1, like the material
    a = 2.0 * z_mud * w1                     # mass-proportional: zeta_mud on mode 1, like the mud's drag
    if a == 0.0 and b == 0.0:
        b = 1e-12                            # an undamped basis: the split needs one coefficient > 0
    params = basis.params.replace(string_inertia=inertia, torsional_stiffness=k, bha_inertia=el.bha_inertia,
                                  rayleigh_inertia=a, rayleigh_stiffness=b, torsional_damping=a * inertia + b * k)
    text = (f"{n} equal elements of k_e = {n} k, k = {k:.4g} N m/rad (the sections in series); pipe inertia "
            f"{el.pipe_inertia:.4g} kg m^2 spread over the nodes, the BHA's {el.bha_inertia:.4g} kg m^2 at the bottom; "
            f"Rayleigh a = 2 zeta_mud omega_1 = {a:.4g} 1/s, b = 2 zeta_mat / omega_1 = {b:.4g} s with the string's "
            f"omega_1 = {w1:.4g} rad/s, zeta_mat = {z_mat:.4f}, zeta_mud = {z_mud:.4f}")
    return DesignModel(f"coarse-string-N{n}", config, params, text, _basis_text(basis))


def design_model(basis: DesignBasis, string_elements: int = 1, bit_rock: str = "tucker-wang",
                 top_drive: str = "speed-loop", friction: bool = False) -> DesignModel:
    """The design model of ``string_elements`` (1: :func:`fitted_pendulum`, more: :func:`coarse_string`).

    ``friction``: carry the basis string's contact friction on the model's nodes (default ``False``).
    """
    if string_elements == 1:
        return fitted_pendulum(basis, bit_rock, top_drive, friction)
    return coarse_string(basis, string_elements, bit_rock, top_drive, friction)
