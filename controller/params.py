"""Parameter sets of the real-time layer: immutable records with an id and provenance.

A :class:`ParameterSet` is what the cognitive layer proposes, the reflective layer validates
and the real-time layer runs. It holds the observer (nominal model, CAN delay, gains), the
damping controller and the output envelope. The controller is

    G_c(z) = (1 - z^-1) * (n0 + n1 z^-1 + n2 z^-2) / (1 + a1 z^-1 + a2 z^-2 + a3 z^-3)

so that the zero at z = 1 is part of the structure: the kernel differences its input first,
and a constant input gives an output that decays to exactly 0, whatever the coefficients.
:func:`rt_record` converts a set once into the float64 record the kernels use.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

__all__ = [
    "ObserverParams",
    "DampingController",
    "Envelope",
    "ParameterSet",
    "RT_FIELDS",
    "rt_record",
    "controller_tf",
    "controller_from_zpk",
]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, validate_default=True)


class ObserverParams(_Model):
    """Nominal model of the observer (seed eq. 2), the CAN delay it assumes, and its gains."""

    J1_kgm2: float = Field(gt=0.0, le=1.0e3)
    J2_kgm2: float = Field(gt=0.0, le=1.0e4)
    stiffness_Nm_per_rad: float = Field(gt=0.0, le=1.0e8)
    backlash_half_width_rad: float = Field(ge=0.0, le=1.0)
    delay_samples: int = Field(ge=0, le=10_000, strict=True)
    L: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] = Field(
        description="gains, rows w1_hat, w2_hat, dphi_hat; columns w1 error, delayed w2 error"
    )
    w2_frame_period_samples: int = Field(
        1, ge=1, le=10_000, strict=True,
        description="the w2 frame period the gains are designed for, in ticks; 1: the w2 correction runs every "
        "tick on the value received last (the seed's observer); > 1: it runs only at the ticks a frame arrives "
        "(input w2_new), with gains matched to the period",
    )
    L_load: tuple[float, float] = Field(
        (0.0, 0.0),
        description="gains of a load-torque estimate T_load_hat (a random walk acting on J2), columns as L; "
        "(0, 0): the seed's observer, which has no load and leaves it to the feedback of the errors",
    )
    w2_deadband_rad_s: float = Field(
        0.0, ge=0.0, le=1.0e3,
        description="half the quantum of the received wheel speed: a w2 error within it is what the quantisation "
        "can make, and the correction takes only (1 - w2_deadband_depth) of it (the part beyond it in full); "
        "0: the linear correction",
    )
    w2_deadband_depth: float = Field(
        0.0, ge=0.0, le=1.0,
        description="how much of a w2 error within the deadband the correction leaves out: 0 none (linear), "
        "1 all (a dead zone); the loop must hold the dead-zone condition for every w2 gain from 1 - depth to 1 "
        "(cognitive.design.dead_zone)",
    )


class DampingController(_Model):
    """G_c(z) = (1 - z^-1) * num(z^-1) / den(z^-1); ``den[0]`` must be 1."""

    num: tuple[float, float, float]
    den: tuple[float, float, float, float]

    @field_validator("den")
    @classmethod
    def _monic(cls, v):
        if v[0] != 1.0:
            raise ValueError(f"den[0] must be 1 (normalise the denominator), got {v[0]}")
        return v

    @model_validator(mode="after")
    def _stable(self) -> "DampingController":
        r = np.roots(self.den)
        if np.any(np.abs(r) >= 1.0):
            raise ValueError(f"controller poles must lie inside the unit circle, got |p| = {np.abs(r).round(6).tolist()}")
        return self


class Envelope(_Model):
    """Output envelope of T_ctrl (a torque monitor in the spirit of E-Gas level 2)."""

    T_ctrl_max_Nm: float = Field(50.0, gt=0.0, le=1.0e4, description="saturation of |T_ctrl|")
    rate_limit_Nm_per_s: float = Field(1.0e5, gt=0.0, le=1.0e9, description="limit of |dT_ctrl/dt|")
    fade_time_s: float = Field(0.05, ge=0.0, le=100.0, description="fade-in / fade-out time of the damping")
    speed_fade_rad_s: tuple[float, float] = Field(
        (0.0, 0.0), description="damping fades in with |w1| from the first to the second speed; (0, 0): always on"
    )
    require_w2_valid: bool = Field(True, description="fade the damping out while w2 is invalid")

    @field_validator("speed_fade_rad_s")
    @classmethod
    def _band(cls, v):
        lo, hi = v
        if not (0.0 <= lo <= hi):
            raise ValueError(f"need 0 <= low <= high, got {v}")
        return v


class ParameterSet(_Model):
    """Everything the real-time layer needs, with an id and where it came from."""

    id: str = Field(min_length=1, max_length=200)
    provenance: str = Field("", max_length=10_000)
    sample_time_s: float = Field(gt=0.0, le=1.0)
    observer: ObserverParams
    controller: DampingController
    envelope: Envelope = Envelope()


#: fields of the real-time record (one slot)
RT_FIELDS = (
    "ts_J1", "ts_J2", "half_ts", "C", "phiB",
    "L11", "L12", "L21", "L22", "L31", "L32", "L41", "L42",
    "n0", "n1", "n2", "a1", "a2", "a3",
    "T_max", "dT_max", "fade_step", "w_lo", "w_band_inv", "require_w2", "w2_at_arrival",
    "w2_db", "w2_db_depth",
)  # fmt: skip


def rt_record(ps: ParameterSet) -> np.ndarray:
    """The float64 record of a parameter set for the real-time kernels (read only)."""
    ts = ps.sample_time_s
    o, c, e = ps.observer, ps.controller, ps.envelope
    lo, hi = e.speed_fade_rad_s
    rec = np.array(
        [ts / o.J1_kgm2, ts / o.J2_kgm2, ts / 2.0, o.stiffness_Nm_per_rad, o.backlash_half_width_rad,
         *np.asarray(o.L).ravel(), *o.L_load, *c.num, *c.den[1:],
         e.T_ctrl_max_Nm, e.rate_limit_Nm_per_s * ts,
         1.0 if e.fade_time_s <= ts else ts / e.fade_time_s,
         lo, (1.0 / (hi - lo)) if hi > lo else (math.inf if hi > 0.0 else 0.0),
         1.0 if e.require_w2_valid else 0.0, 1.0 if o.w2_frame_period_samples > 1 else 0.0,
         o.w2_deadband_rad_s, o.w2_deadband_depth],
        dtype=np.float64,
    )  # fmt: skip
    rec.flags.writeable = False
    return rec


def controller_tf(c: DampingController) -> tuple[np.ndarray, np.ndarray]:
    """(b, a) of G_c in powers of z^-1, with the (1 - z^-1) factor multiplied out."""
    return np.convolve([1.0, -1.0], c.num), np.asarray(c.den, dtype=float)


def controller_from_zpk(zeros, poles, gain: float) -> DampingController:
    """G_c(z) = gain * (z - 1) * prod(z - zeros) / prod(z - poles): two zeros, three poles
    (complex ones in conjugate pairs); the zero at z = 1 is added by the structure."""
    zeros, poles = np.atleast_1d(zeros), np.atleast_1d(poles)
    if zeros.size != 2 or poles.size != 3:
        raise ValueError(f"need 2 zeros besides z = 1 and 3 poles, got {zeros.size} and {poles.size}")
    num = gain * np.poly(zeros)
    den = np.poly(poles)
    if np.max(np.abs(num.imag)) > 1e-12 or np.max(np.abs(den.imag)) > 1e-12:
        raise ValueError("complex zeros and poles must come in conjugate pairs")
    # in z^-1: (z-1)(z^2 + ..)/(z^3 + ..) = z^-0 * (1 - z^-1)(n0 + n1 z^-1 + n2 z^-2)/(1 + a1 z^-1 + ..)
    return DampingController(num=tuple(num.real), den=tuple(den.real))
