"""The shadow run: a candidate's observer replayed per tick on the live signals, started from the
live observer's state, beside the active one; the monitor compares their w1 innovations over
its drift band."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import sosfilt, sosfilt_zi

from controller import rt
from controller.params import ParameterSet
from ocm import loop as lp
from ocm.store.columns import RT_INPUTS
from reflective.monitor import innovations

__all__ = ["Shadow", "warm_replay", "start_shadow", "shadow_step", "loop_params_observer", "equivalent_twist"]


def loop_params_observer(loop: lp.ClosedLoop, slot: int) -> tuple[float, float]:
    """(stiffness, backlash half width) of the observer model in a slot of vehicle 0."""
    rec = lp.lane_values_params(loop, "rt1" if slot else "rt0")[0]
    return float(rec[rt.C_]), float(rec[rt.PHIB])


def equivalent_twist(dphi: float, C_a: float, phib_a: float, C_c: float, phib_c: float) -> float:
    """The twist at which a model (C_c, phib_c) has the gear torque that (C_a, phib_a) has at
    ``dphi``; in the gap, the same relative position in it."""
    T = C_a * (dphi - min(max(dphi, -phib_a), phib_a))
    if T > 0.0:
        return T / C_c + phib_c
    if T < 0.0:
        return T / C_c - phib_c
    return dphi / phib_a * phib_c if phib_a > 0.0 else 0.0


@dataclass(frozen=True)
class Shadow:
    """A candidate's replayed real-time layer (``layer``, ``state``: advanced in place by
    :func:`reflective.monitor.innovations`) and the band-pass filter states of the active and
    the candidate's innovations."""

    set_id: str
    layer: object
    state: object
    zi_active: np.ndarray
    zi_candidate: np.ndarray


def warm_replay(loop: lp.ClosedLoop, state: lp.LoopState, ps: ParameterSet):
    """A per-tick real-time layer with ``ps`` (:func:`controller.rt.make_realtime`) and its state,
    the observer started from the state (and the delay ring) of the loop's active observer at
    this tick boundary."""
    n = int(loop.ints[lp.I_NRING])
    layer = rt.make_realtime(ps, w2_jitter_samples=n - max(ps.observer.delay_samples, 1))
    st = rt.initial_rt_state(layer)
    x = lp.lane_values(loop, state, "rtx")[0]
    active = int(x[rt.RT_XFADE_STATE.index("active")])
    slot = lp.lane_values(loop, state, "rt1" if active else "rt0")[0]
    st.S[: rt.NRS] = slot
    # the shaft twist re-expressed so that the candidate's model gives the same gear torque
    # estimate (its stiffness and backlash may differ: a copied twist would start it off by
    # their ratio)
    observer = loop_params_observer(loop, active)
    j = rt.RT_SLOT_STATE.index("dphih")
    st.S[j] = equivalent_twist(float(slot[j]), *observer, ps.observer.stiffness_Nm_per_rad, ps.observer.backlash_half_width_rad)
    st.R[:n] = state.CR.reshape(-1, 2, n, loop.W)[0, active, :, 0]
    st.k = state.k
    return layer, st


def start_shadow(loop: lp.ClosedLoop, state: lp.LoopState, ps: ParameterSet, sos: np.ndarray) -> Shadow:
    """The shadow run of ``ps`` from this tick boundary (:func:`warm_replay`), its band-pass
    filters (``sos``) at rest."""
    layer, st = warm_replay(loop, state, ps)
    zi = sosfilt_zi(sos) * 0.0
    return Shadow(ps.id, layer, st, zi, zi.copy())


def shadow_step(shadow: Shadow, sos: np.ndarray, sig: dict[str, np.ndarray]) -> tuple[Shadow, float, float]:
    """One supervisor period of the shadow run on the period's signals ``sig``.

    Returns
    -------
    (Shadow, float, float)
        The shadow advanced, and the RMS of the active and of the candidate's w1 innovation
        band-passed by ``sos`` (NaN for the candidate when its innovation is not finite).
    """
    U = np.column_stack([sig[c] for c in RT_INPUTS])
    e_c = innovations(shadow.layer, shadow.state, U)
    e_a = sig["w1_innovation_rad_s"]
    ya, zi_a = sosfilt(sos, np.where(np.isfinite(e_a), e_a, 0.0), zi=shadow.zi_active)
    yc, zi_c = sosfilt(sos, np.where(np.isfinite(e_c), e_c, 0.0), zi=shadow.zi_candidate)
    rms_c = float(np.sqrt(np.mean(yc * yc))) if np.isfinite(e_c).all() else math.nan
    return Shadow(shadow.set_id, shadow.layer, shadow.state, zi_a, zi_c), float(np.sqrt(np.mean(ya * ya))), rms_c
