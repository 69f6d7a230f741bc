"""User-supplied plant dynamics: a drive train that is not one of the built-in models plugs into
the compiled closed loop without editing the package (``[plant] model = "user"``).

A :class:`PlantModel` is the protocol:

- ``state_fields``: names of the state, at most :data:`MAX_STATES`; the first two are ``"w1"``
  (motor speed, what the encoder measures) and ``"w2"`` (wheel speed, motor-referred, what the
  CAN wheel-speed signal carries). A field named ``"dphi"`` is recorded as ``dphi_rad`` and one
  named ``"w3"`` as ``w3_rad_s`` (else those columns are NaN).
- ``param_fields``: names of the parameters, at most :data:`MAX_PARAMS`.
- ``derivatives(p, x, T_ref, T_load, T_brake) -> dx``: a numba ``@njit`` function; ``p`` and
  ``x`` are tuples of floats in the order of the fields, ``dx`` a tuple as long as ``x``.
  ``T_ref`` is the torque demand to the motor (its torque loop is part of the plant),
  ``T_load`` the constant load of ``[plant.load]`` plus the drive's disturbance, ``T_brake``
  the drive's brake torque (both motor-referred, positive when they resist motion). Other load
  terms of ``[plant.load]`` (viscous, aerodynamic, rolling) are the model's to apply, from its
  parameters.
- ``outputs(p, x, T_load, T_brake) -> (T_gear, T_load_total, T_mot)``: ``@njit``; the shaft
  torque, everything that resists w2, and the motor's air-gap torque, at the state ``x``.
- ``parameters(plant: PlantConfig, timing: TimingConfig) -> {name: value}``: Python, optional;
  default: ``[plant.user] params`` as given. It can derive parameters from the two-mass keys
  of ``[plant]`` (which remain what the design and the analysis take for this drive train).
- ``initial_state(plant: PlantConfig, speed_rad_s) -> sequence``: Python, optional; default:
  every field whose name starts with ``w`` at the speed, the rest 0.

The loop integrates ``derivatives`` with the built-in models' scheme (RK4, ``rk4_substeps``
per tick, inputs held over the tick). The kernels that read the model's fields from the loop's
banks are generated for the model's sizes (:func:`kernel_source`); the loop's runners with them
are a module written for the model and cached by numba (:func:`ocm.loop.kernel.user_runners`),
or, for a model whose functions are not importable by name, compiled in each process
(:func:`kernels`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from numba import njit
from numba.core.registry import CPUDispatcher

from sim.config import PlantConfig, TimingConfig
from sim.layout import at
from sim.fields import PLANT_FIELDS, STATE_FIELDS
from sim.plugins import PluginError, load_object

__all__ = ["PlantModel", "MAX_STATES", "MAX_PARAMS", "N_BASE", "resolve", "user_parameters", "user_initial_state"]

#: state width of the loops' plant section (the widest built-in model)
MAX_STATES = len(STATE_FIELDS["extended"])
#: the parameter record keeps the two-mass fields first (the loop's constant load among them)
N_BASE = PLANT_FIELDS.index("slope2") + 1
#: the rest of the plant record
MAX_PARAMS = len(PLANT_FIELDS) - N_BASE


@dataclass(frozen=True, eq=False)
class PlantModel:
    """A user's drive-train model (the protocol of this module's docstring)."""

    state_fields: tuple[str, ...]
    param_fields: tuple[str, ...]
    derivatives: Any
    outputs: Any
    parameters: Callable[[PlantConfig, TimingConfig], Mapping[str, float]] | None = None
    initial_state: Callable[[PlantConfig, float], Sequence[float]] | None = None
    name: str = "user plant"

    def __post_init__(self):
        sf, pf = tuple(self.state_fields), tuple(self.param_fields)
        object.__setattr__(self, "state_fields", sf)
        object.__setattr__(self, "param_fields", pf)
        for what, f in (("state_fields", sf), ("param_fields", pf)):
            if any(not isinstance(n, str) or not n.isidentifier() for n in f):
                raise PluginError(f"{self.name}: {what} must be identifiers, got {list(f)}")
            if len(set(f)) != len(f):
                raise PluginError(f"{self.name}: {what} has duplicate names: {list(f)}")
        if not 2 <= len(sf) <= MAX_STATES or sf[:2] != ("w1", "w2"):
            raise PluginError(
                f"{self.name}: state_fields must start with 'w1', 'w2' (motor and wheel speed) and have "
                f"2 to {MAX_STATES} fields, got {list(sf)}"
            )
        if not 1 <= len(pf) <= MAX_PARAMS:
            raise PluginError(f"{self.name}: param_fields must have 1 to {MAX_PARAMS} fields, got {len(pf)}")
        for what in ("derivatives", "outputs"):
            if not isinstance(getattr(self, what), CPUDispatcher):
                raise PluginError(f"{self.name}: {what} must be a numba @njit function, got {getattr(self, what)!r}")


_RESOLVED: dict[str, PlantModel] = {}


def resolve(cfg: PlantConfig) -> PlantModel:
    """The :class:`PlantModel` of a ``model = "user"`` plant (imported once per process)."""
    if cfg.model != "user" or cfg.user is None:
        raise ValueError(f'not a user plant: model = "{cfg.model}"')
    spec = cfg.user.model
    m = _RESOLVED.get(spec)
    if m is None:
        obj = load_object(spec, "[plant.user] model")
        if not isinstance(obj, PlantModel) and callable(obj):
            obj = obj()
        if not isinstance(obj, PlantModel):
            raise PluginError(f"[plant.user] model {spec!r} is a {type(obj).__name__}, not a sim.userplant.PlantModel")
        m = _RESOLVED[spec] = obj
    return m


def user_parameters(cfg: PlantConfig, timing: TimingConfig) -> np.ndarray:
    """The model's parameters in the order of its ``param_fields``, checked at a test point
    (the model's functions are called once there, so that a wrong model fails here, by name,
    rather than inside the compiled loop)."""
    m = resolve(cfg)
    try:
        given = dict(m.parameters(cfg, timing) if m.parameters is not None else cfg.user.params)
    except Exception as e:
        raise PluginError(f"[plant.user] {cfg.user.model!r}: its parameters() failed: {type(e).__name__}: {e}") from None
    missing = [n for n in m.param_fields if n not in given]
    extra = sorted(set(given) - set(m.param_fields))
    if missing or extra:
        raise PluginError(
            f"[plant.user] params of {cfg.user.model!r}: missing {missing}, unknown {extra}; "
            f"the model's param_fields are {list(m.param_fields)}"
        )
    try:
        p = np.array([float(given[n]) for n in m.param_fields])
    except (TypeError, ValueError) as e:
        raise PluginError(f"[plant.user] params of {cfg.user.model!r}: {e}") from None
    bad = [n for n, v in zip(m.param_fields, p) if not math.isfinite(v)]
    if bad:
        raise PluginError(f"[plant.user] params of {cfg.user.model!r}: {bad} are not finite")
    _check_at(m, cfg, p, user_initial_state(cfg, 1.0))
    return p


def user_initial_state(cfg: PlantConfig, speed_rad_s: float = 0.0) -> np.ndarray:
    m = resolve(cfg)
    if m.initial_state is None:
        return np.array([speed_rad_s if n.startswith("w") else 0.0 for n in m.state_fields])
    x = np.asarray(m.initial_state(cfg, speed_rad_s), dtype=np.float64)
    if x.shape != (len(m.state_fields),) or not np.all(np.isfinite(x)):
        raise PluginError(
            f"{m.name}: initial_state must give {len(m.state_fields)} finite numbers, got {x!r}"
        )
    return x


def _check_at(m: PlantModel, cfg: PlantConfig, p: np.ndarray, x: np.ndarray) -> None:
    pt, xt = tuple(float(v) for v in p), tuple(float(v) for v in x)
    try:
        dx = m.derivatives(pt, xt, 1.0, 1.0, 0.0)
        out = m.outputs(pt, xt, 1.0, 0.0)
    except Exception as e:  # numba typing errors are long: name the model first
        raise PluginError(f"{m.name} ({cfg.user.model!r}) cannot be evaluated: {type(e).__name__}: {e}") from None
    if not isinstance(dx, tuple) or len(dx) != len(xt):
        raise PluginError(f"{m.name}: derivatives must return a tuple of {len(xt)} numbers, got {dx!r}")
    if not isinstance(out, tuple) or len(out) != 3:
        raise PluginError(f"{m.name}: outputs must return (T_gear, T_load_total, T_mot), got {out!r}")
    if not all(math.isfinite(v) for v in dx + out):
        raise PluginError(f"{m.name}: derivatives or outputs are not finite at a rolling state: {dx}, {out}")


# ---------------------------------------------------------------------------------------------
# kernels generated for a model's sizes (the loop calls them like the built-in models' kernels)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Kernels:
    """``step(P, pb, X, xb, W, i, Tref, Tl, Tb, h)``: one RK4 step in place;
    ``outputs(P, pb, X, xb, W, i, Tl, Tb) -> (T_gear, T_load, T_mot)``;
    ``recorded(X, xb, W, i) -> (dphi, w3)``."""

    step: Any
    outputs: Any
    recorded: Any


def _tuple(items: list[str]) -> str:
    return "(" + ", ".join(items) + ",)"


def kernel_source(m: PlantModel) -> str:
    """The source of the model's bank kernels ``step``, ``outputs`` and ``recorded``, generated
    for its sizes; it names the model's functions ``deriv`` and ``outs`` (and ``at``, ``np``)."""
    n, q = len(m.state_fields), len(m.param_fields)
    p = _tuple([f"P[at(pb, {N_BASE + j}, W, i)]" for j in range(q)])
    x = _tuple([f"X[at(xb, {j}, W, i)]" for j in range(n)])

    def stage(a: str, k: str) -> str:
        return _tuple([f"x[{j}] + {a} * {k}[{j}]" for j in range(n)])

    update = "\n".join(
        f"    X[at(xb, {j}, W, i)] = x[{j}] + h6 * (k1[{j}] + 2.0 * k2[{j}] + 2.0 * k3[{j}] + k4[{j}])"
        for j in range(n)
    )
    rec = ", ".join(
        f"X[at(xb, {m.state_fields.index(f)}, W, i)]" if f in m.state_fields else "np.nan" for f in ("dphi", "w3")
    )
    return f"""
def step(P, pb, X, xb, W, i, Tref, Tl, Tb, h):
    p = {p}
    x = {x}
    h2 = 0.5 * h
    k1 = deriv(p, x, Tref, Tl, Tb)
    k2 = deriv(p, {stage("h2", "k1")}, Tref, Tl, Tb)
    k3 = deriv(p, {stage("h2", "k2")}, Tref, Tl, Tb)
    k4 = deriv(p, {stage("h", "k3")}, Tref, Tl, Tb)
    h6 = h / 6.0
{update}


def outputs(P, pb, X, xb, W, i, Tl, Tb):
    T = outs({p}, {x}, Tl, Tb)
    return T[0], T[1], T[2]


def recorded(X, xb, W, i):
    return {rec}
"""


#: numba's options of the model's bank kernels
KERNEL_OPTIONS = dict(error_model="numpy", _nrt=False, no_cpython_wrapper=True)


@functools.cache  # per model object (PlantModel hashes by identity)
def kernels(m: PlantModel) -> Kernels:
    """The model's bank kernels (generated and compiled lazily, once per model and process)."""
    ns: dict = {"at": at, "np": np, "deriv": m.derivatives, "outs": m.outputs}
    exec(compile(kernel_source(m), f"<sim.userplant kernels of {m.name}>", "exec"), ns)
    return Kernels(*(njit(**KERNEL_OPTIONS)(ns[f]) for f in ("step", "outputs", "recorded")))
