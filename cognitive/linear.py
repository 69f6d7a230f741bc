"""Linear analysis of the damping loop in contact (backlash closed): plant, CAN delay, observer
and G_c(z) as one discrete system; closed-loop poles, damping ratios, the loop transfer at the
controller output and its modulus margin; the observer's error dynamics with the delay line.

Every model here is built by applying the same linear tick map that the real-time kernels
run (seed eq. 2 with the errata; G_c as differencer + DF2T) to unit vectors, so the analysis
cannot drift from the implementation; the plant is the design two-mass model (seed eq. 1)
with its motor torque loop, discretised exactly (zero-order hold).
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from controller.params import ParameterSet

__all__ = [
    "PlantLinear",
    "plant_linear",
    "LoopModel",
    "loop_model",
    "damping_ratio",
    "mode_frequency_hz",
    "closed_loop_poles",
    "stability_radius",
    "drive_train_mode",
    "margin_grid",
    "loop_response",
    "open_loop_transfer",
    "modulus_margin",
    "open_loop_response",
    "observer_error_matrix",
    "delay_rings",
    "observer_load_bias",
    "OpenLoop",
    "open_loop",
    "with_plant",
    "controller_state_space",
    "gc_at",
    "closed_loop_matrix",
    "lifted_poles",
    "loop_poles",
    "frame_period",
    "frequency_responses",
    "observer_spectral_radius",
    "resolvent",
    "ControlSystems",
    "control_systems",
    "controller_from_tf",
]


@dataclass(frozen=True)
class PlantLinear:
    """The design plant in contact, discretised: x' = A x + B T_ref; x = [w1, w2, dphi, Tm, dTm]."""

    A: np.ndarray
    B: np.ndarray
    ts: float
    f0_hz: float


def plant_linear(J1, J2, C, d, motor_bandwidth_hz, motor_damping_ratio, c1, ts) -> PlantLinear:
    """Exact ZOH discretisation of the two-mass model with backlash closed (linear in contact)."""
    wm = 2.0 * math.pi * motor_bandwidth_hz
    Ac = np.array(
        [
            [-d / J1, d / J1, -C / J1, 1.0 / J1, 0.0],
            [d / J2, -(d + c1) / J2, C / J2, 0.0, 0.0],
            [1.0, -1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, 0.0, -wm * wm, -2.0 * motor_damping_ratio * wm],
        ]
    )
    Bc = np.array([0.0, 0.0, 0.0, 0.0, wm * wm])
    M = np.zeros((6, 6))
    M[:5, :5] = Ac * ts
    M[:5, 5] = Bc * ts
    E = expm(M)
    f0 = math.sqrt(C * (1.0 / J1 + 1.0 / J2)) / (2.0 * math.pi)
    return PlantLinear(E[:5, :5], E[:5, 5], ts, f0)


def damping_ratio(z: np.ndarray, ts: float) -> np.ndarray:
    """Damping ratio of discrete poles, via s = ln(z)/ts."""
    s = np.log(np.asarray(z, dtype=complex)) / ts
    return -s.real / np.maximum(np.abs(s), 1e-300)


def mode_frequency_hz(z: np.ndarray, ts: float) -> np.ndarray:
    """Natural frequency of discrete poles, |ln(z)| / (2 pi ts)."""
    return np.abs(np.log(np.asarray(z, dtype=complex))) / (2.0 * math.pi * ts)


# --- the loop as one linear tick map ---------------------------------------------------------


@dataclass(frozen=True)
class LoopModel:
    """ξ' = A ξ + B T_driver (closed loop), and the loop opened at T_ctrl: ξ' = Ao ξ + Bo v,
    T_gear_hat = Co ξ (the controller state is then outside the loop, see Gc)."""

    A: np.ndarray
    B: np.ndarray
    Ao: np.ndarray
    Bo: np.ndarray
    Co: np.ndarray
    ts: float
    f0_hz: float
    n_plant: int
    ps: ParameterSet
    frames: int = 1
    A_frames: tuple[np.ndarray, np.ndarray] | None = None


def _sizes(N: int, load: bool = False):
    nx, nd = 5, N  # plant, plant-side CAN delay line of w2
    no, nr = (4 if load else 3), N  # observer (w1, w2, dphi[, T_load]), its ring of past w2_hat
    nc = 4  # controller: u_prev, z1, z2, z3
    return nx, nd, no, nr, nc


def delay_rings(N: int, load: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The indices, in an :class:`OpenLoop`'s state, of the plant-side delay line of the measured
    w2 (entry i: w2 of i + 1 ticks before) and of the observer's ring of its past w2 estimates
    (aligned with it), each N long; the open loop's order is 8 + 2 N (+1 with a load estimate)."""
    nx, nd, no, nr, _ = _sizes(N, load)
    return np.arange(nx, nx + nd), np.arange(nx + nd + no, nx + nd + no + nr)


def _gc_tick(c, u: float, s: np.ndarray, gain: float = 1.0):
    """One tick of G_c as the kernels run it (differencer, then DF2T): input u = T_gear_hat(k),
    state s = [u_prev, z1, z2, z3]; returns (T_ctrl(k), next state)."""
    n0, n1, n2 = (gain * q for q in c.num)
    a1, a2, a3 = c.den[1:]
    u_prev, z1, z2, z3 = s
    d = u - u_prev
    y = n0 * d + z1
    return y, np.array([u, n1 * d - a1 * y + z2, n2 * d - a2 * y + z3, -a3 * y])


def _tick(plant: PlantLinear, ps: ParameterSet, xi: np.ndarray, Tdrv: float, v: float | None, gain: float = 1.0,
          w2_noise: float = 0.0, w2_weight: float = 1.0):
    """One tick of the linearised loop (the kernels' order); with ``v`` given, T_ctrl = v
    (loop opened at the controller output) and the controller part is left untouched;
    ``w2_noise`` is added to the delayed w2 measurement; the w2 error is weighted by
    ``w2_weight`` (1: a frame arrives at this tick, 0: none, 1/P: the average over a frame
    period of P ticks)."""
    o = ps.observer
    ts = ps.sample_time_s
    N = o.delay_samples
    load = has_load_estimate(ps)
    nx, nd, no, nr, nc = _sizes(N, load)
    x = xi[:nx]
    dl = xi[nx : nx + nd]
    w1h, w2h, dph = xi[nx + nd : nx + nd + 3]
    tlh = xi[nx + nd + 3] if load else 0.0
    ring = xi[nx + nd + no : nx + nd + no + nr]
    L = np.asarray(o.L)
    Ll = o.L_load
    # sensors at tick k: w1, T_mot exact; w2 through the delay line
    w1, Tm = x[0], x[3]
    w2m = (dl[-1] if N > 0 else x[1]) + w2_noise
    # observer error and ring (w2_hat(k-N) is the oldest ring entry)
    e1 = w1 - w1h
    e2 = w2_weight * (w2m - (ring[-1] if N > 0 else w2h))
    u = o.stiffness_Nm_per_rad * dph  # in contact, as a deviation (the backlash offset is a constant)
    if v is None:
        Tc, cz = _gc_tick(ps.controller, u, xi[nx + nd + no + nr :], gain)
    else:
        Tc, cz = v, xi[nx + nd + no + nr :]
    w1n = w1h + ts / o.J1_kgm2 * (Tm - u) + L[0, 0] * e1 + L[0, 1] * e2
    w2n = w2h + ts / o.J2_kgm2 * (u - tlh) + L[1, 0] * e1 + L[1, 1] * e2
    dphn = dph + ts / 2.0 * (w1n - w2n + w1h - w2h) + L[2, 0] * e1 + L[2, 1] * e2
    tln = tlh + Ll[0] * e1 + Ll[1] * e2
    ring_n = np.r_[w2h, ring[:-1]] if N > 0 else ring
    dl_n = np.r_[x[1], dl[:-1]] if N > 0 else dl
    x_n = plant.A @ x + plant.B * (Tdrv + Tc)
    obs_n = [w1n, w2n, dphn, tln] if load else [w1n, w2n, dphn]
    return np.r_[x_n, dl_n, obs_n, ring_n, cz], u


def frame_period(ps: ParameterSet) -> int:
    """The w2 frame period (ticks) the observer of ``ps`` is designed for (1: every tick)."""
    return ps.observer.w2_frame_period_samples


def loop_model(plant: PlantLinear, ps: ParameterSet, gain: float = 1.0) -> LoopModel:
    """The loop as matrices, built from the tick map; ``gain`` scales G_c (0: no control).
    For an observer designed for frames every P > 1 ticks the matrices are the average over a
    frame period (the w2 error weighted 1/P every tick, the model of the frequency responses)
    and ``A_frames`` holds the tick maps with and without an arrival, whose product over a
    period (:func:`lifted_poles`) decides stability and damping."""
    N = ps.observer.delay_samples
    n = sum(_sizes(N, has_load_estimate(ps)))
    I = np.eye(n)
    P = frame_period(ps)

    def closed(weight):
        return np.column_stack([_tick(plant, ps, I[:, j], 0.0, None, gain, w2_weight=weight)[0] for j in range(n)])

    A = closed(1.0 / P)
    frames = None if P == 1 else (closed(1.0), closed(0.0))
    B = _tick(plant, ps, np.zeros(n), 1.0, None, gain)[0]
    Ao = np.column_stack([_tick(plant, ps, I[:, j], 0.0, 0.0, w2_weight=1.0 / P)[0] for j in range(n)])
    Bo = _tick(plant, ps, np.zeros(n), 0.0, 1.0)[0]
    Co = np.array([_tick(plant, ps, I[:, j], 0.0, 0.0)[1] for j in range(n)])
    return LoopModel(A, B, Ao, Bo, Co, ps.sample_time_s, plant.f0_hz, 5, ps, P, frames)


@dataclass(frozen=True)
class OpenLoop:
    """Plant, CAN delay line and observer with the loop opened at T_ctrl and without G_c:
    ξ' = A ξ + B T_ctrl + E v, T_gear_hat = C ξ, where v is noise on the delayed w2
    measurement. None of it depends on G_c, so a design builds it once per plant and observer
    and assembles the closed loop of each candidate G_c with :func:`closed_loop_matrix`."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    E: np.ndarray
    ts: float
    f0_hz: float
    #: the w2 frame period P of the observer (ticks); for P > 1, A and E are the average over a
    #: period (the w2 error weighted 1/P) and A_frames the tick maps with and without an arrival
    frames: int = 1
    A_frames: tuple[np.ndarray, np.ndarray] | None = None


def open_loop(plant: PlantLinear, ps: ParameterSet) -> OpenLoop:
    """The :class:`OpenLoop` of ``plant`` with the observer of ``ps`` (its G_c is ignored)."""
    N = ps.observer.delay_samples
    sizes = _sizes(N, has_load_estimate(ps))
    n = sum(sizes) - sizes[-1]
    nc = sizes[-1]
    I = np.eye(n + nc)
    P = frame_period(ps)

    def tick_map(weight):
        cols = [_tick(plant, ps, I[:, j], 0.0, 0.0, w2_weight=weight) for j in range(n)]
        return np.column_stack([c[0][:n] for c in cols]), np.array([c[1] for c in cols])

    A, C = tick_map(1.0 / P)
    frames = None if P == 1 else (tick_map(1.0)[0], tick_map(0.0)[0])
    z = np.zeros(n + nc)
    B = _tick(plant, ps, z, 0.0, 1.0)[0][:n]
    # white noise on the frames: one independent value per frame period, taken with the full
    # gain; the averaged loop takes it every tick with 1/P of it, so the same power per period
    # needs a per-tick noise std of sqrt(P): the weight 1/sqrt(P)
    E = _tick(plant, ps, z, 0.0, 0.0, w2_noise=1.0, w2_weight=1.0 / math.sqrt(P))[0][:n]
    return OpenLoop(A, B, C, E, ps.sample_time_s, plant.f0_hz, P, frames)


def with_plant(ol: OpenLoop, plant: PlantLinear) -> OpenLoop:
    """``ol`` with another plant of the same structure (the same observer and delay): the
    plant's tick map is the top-left 5 x 5 block of the open loop and its input the first 5
    entries of B; nothing else depends on the plant (the observer reads w1, the delayed w2 and
    T_mot from the plant's state). Equal to :func:`open_loop` of that plant, for a fraction of
    its cost (tested); the dead-zone check builds its stiffness family with it."""
    def swapped(M):
        M = M.copy()
        M[:5, :5] = plant.A
        return M

    B = ol.B.copy()
    B[:5] = plant.B
    frames = None if ol.A_frames is None else tuple(swapped(M) for M in ol.A_frames)
    return OpenLoop(swapped(ol.A), B, ol.C, ol.E, ol.ts, plant.f0_hz, ol.frames, frames)


def controller_state_space(c, gain: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(Ac, Bc, Cc, Dc) of G_c as the kernels run it (state [u_prev, z1, z2, z3]), built from
    the same tick map: s' = Ac s + Bc u, T_ctrl = Cc s + Dc u."""
    # what _gc_tick does, written out: d = u - u_prev, y = n0 d + z1, s' = [u, n1 d - a1 y + z2,
    # n2 d - a2 y + z3, -a3 y] (a test checks it against _gc_tick on unit vectors)
    n0, n1, n2 = (gain * q for q in c.num)
    a1, a2, a3 = c.den[1:]
    Cc = np.array([-n0, 1.0, 0.0, 0.0])
    Ac = np.array([
        [0.0, 0.0, 0.0, 0.0],
        [-n1 + a1 * n0, -a1, 1.0, 0.0],
        [-n2 + a2 * n0, -a2, 0.0, 1.0],
        [a3 * n0, -a3, 0.0, 0.0],
    ])  # fmt: skip
    Bc = np.array([1.0, n1 - a1 * n0, n2 - a2 * n0, -a3 * n0])
    return Ac, Bc, Cc, float(n0)


def closed_loop_matrix(ol: OpenLoop, c, gain: float = 1.0, A: np.ndarray | None = None) -> np.ndarray:
    """The closed-loop tick matrix of ``ol`` with G_c = ``c`` (equal to ``loop_model(...).A``);
    ``A``: another open-loop tick map of the same loop instead of ``ol.A`` (one of
    ``ol.A_frames``)."""
    Ac, Bc, Cc, Dc = controller_state_space(c, gain)
    A = ol.A if A is None else A
    top = np.hstack([A + Dc * np.outer(ol.B, ol.C), np.outer(ol.B, Cc)])
    bottom = np.hstack([np.outer(Bc, ol.C), Ac])
    return np.vstack([top, bottom])


def lifted_poles(M_arrival: np.ndarray, M_between: np.ndarray, P: int) -> np.ndarray:
    """The poles of a loop whose w2 correction runs every P ticks, as poles per tick: the
    principal P-th roots of the eigenvalues of one frame period's map
    ``M_arrival @ M_between^(P-1)`` (stacks of matrices allowed). The decay per tick is exact;
    the frequency is the principal one, below half the frame rate 1/(2 P ts) (a mode above it
    shows at its alias, with a damping ratio computed for that lower frequency)."""
    Phi = M_arrival @ np.linalg.matrix_power(M_between, P - 1) if P > 1 else M_arrival
    lam = np.linalg.eigvals(Phi).astype(complex)
    return np.abs(lam) ** (1.0 / P) * np.exp(1j * np.angle(lam) / P)


def loop_poles(ol: OpenLoop, c, gain: float = 1.0) -> np.ndarray:
    """The closed-loop poles (per tick) of ``ol`` with G_c = ``c``: the eigenvalues of the tick
    matrix, or, for an observer designed for frames, the :func:`lifted_poles` of a frame period."""
    if ol.A_frames is None:
        return np.linalg.eigvals(closed_loop_matrix(ol, c, gain))
    return lifted_poles(*(closed_loop_matrix(ol, c, gain, A) for A in ol.A_frames), ol.frames)


def frequency_responses(ol: OpenLoop, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, Nv) at e^{jw ts}: H from T_ctrl and Nv from the w2 measurement noise to T_gear_hat,
    with the loop open. Closed by G_c, the noise reaches T_ctrl as G_c Nv / (1 - G_c H)."""
    out = resolvent(ol.A, np.column_stack([ol.B, ol.E]), ol.C, np.exp(1j * np.asarray(w) * ol.ts))
    return out[:, 0], out[:, 1]


def loop_response(ol: OpenLoop, w: np.ndarray) -> np.ndarray:
    """H alone of :func:`frequency_responses` (one right-hand side: half the work)."""
    return resolvent(ol.A, ol.B, ol.C, np.exp(1j * np.asarray(w) * ol.ts))


#: resolvents kept by the digest of their inputs (:func:`resolvent`), the most recent last
_RESOLVENTS: "OrderedDict[bytes, np.ndarray]" = OrderedDict()
_RESOLVENTS_KEPT = 256
_RESOLVENTS_LOCK = threading.Lock()


def resolvent(A: np.ndarray, B: np.ndarray, C: np.ndarray, z: np.ndarray) -> np.ndarray:
    """C (z I - A)^-1 B for every z (one batched solve); B is (n,) or (n, m).

    A design asks for the same responses many times (every reference damping's run the same
    grids of one open loop, every report the margin grid of loops the design had): the last
    results are kept by the digest of the inputs' bytes and handed out as copies (callers
    write into them). The same inputs give the same bits either way."""
    A, B, C, z = (np.ascontiguousarray(x) for x in (A, B, C, z))
    h = hashlib.blake2b(digest_size=20)
    for x in (A, B, C, z):
        h.update(repr((x.dtype.str, x.shape)).encode())
        h.update(x.data)
    key = h.digest()
    with _RESOLVENTS_LOCK:
        out = _RESOLVENTS.get(key)
        if out is not None:
            _RESOLVENTS.move_to_end(key)
            return out.copy()
    out = _resolvent(A, B, C, z)
    with _RESOLVENTS_LOCK:
        _RESOLVENTS[key] = out
        while len(_RESOLVENTS) > _RESOLVENTS_KEPT:
            _RESOLVENTS.popitem(last=False)
    return out.copy()


def _resolvent(A: np.ndarray, B: np.ndarray, C: np.ndarray, z: np.ndarray) -> np.ndarray:
    Z = z[:, None, None] * np.eye(A.shape[0]) - A
    rhs = np.broadcast_to(B.reshape(A.shape[0], -1).astype(complex), (z.size, A.shape[0], B.reshape(A.shape[0], -1).shape[1]))
    X = np.linalg.solve(Z, rhs)
    out = np.einsum("n,znm->zm", C, X)
    return out[:, 0] if B.ndim == 1 else out


#: a closed-loop pole this close to z = 1 is the drive train rolling freely (w1 = w2, no load
#: loss in the model): G_c's zero at z = 1 leaves it where it is, as it must
RIGID_BODY_TOL = 1e-7


def stability_radius(z: np.ndarray) -> float:
    """Largest |pole| without the free-rolling mode at z = 1 (see RIGID_BODY_TOL): < 1 means
    every oscillation and every estimation error decays."""
    z = np.asarray(z)
    z = z[np.abs(z - 1.0) > RIGID_BODY_TOL]
    return float(np.max(np.abs(z))) if z.size else 0.0


def closed_loop_poles(model: LoopModel) -> np.ndarray:
    """The closed-loop poles per tick (:func:`lifted_poles` for an observer designed for frames)."""
    if model.A_frames is None:
        return np.linalg.eigvals(model.A)
    return lifted_poles(*model.A_frames, model.frames)


def drive_train_mode(plant: PlantLinear, ps: ParameterSet, steps: int = 60, ol: "OpenLoop | None" = None) -> complex:
    """The closed-loop pole of the drive-train mode, followed from the open plant's mode as the
    controller gain goes from 0 to 1 (a root locus); ``ol``: the plant's :class:`OpenLoop` with
    the observer of ``ps``, if already built."""
    z_open = np.linalg.eigvals(plant.A)
    target = z_open[np.argmin(np.abs(mode_frequency_hz(z_open, plant.ts) - plant.f0_hz) - 1e-9 * (z_open.imag > 0))]
    if target.imag < 0:
        target = np.conj(target)
    z = target
    ol = open_loop(plant, ps) if ol is None else ol
    for g in np.linspace(0.0, 1.0, steps + 1):
        p = loop_poles(ol, ps.controller, g)
        p = p[(p.imag >= 0) & (np.abs(p) > 1e-12)]
        z = p[np.argmin(np.abs(np.log(p + 0j) - np.log(z + 0j)))]
    return complex(z)


def controller_response(ps: ParameterSet, w: np.ndarray) -> np.ndarray:
    """G_c(e^{jw ts})."""
    return gc_at(ps.controller, np.exp(-1j * np.asarray(w) * ps.sample_time_s))


def gc_at(c, q: np.ndarray) -> np.ndarray:
    """G_c at q = z^-1: (1 - q)(n0 + n1 q + n2 q^2) / (1 + a1 q + a2 q^2 + a3 q^3)."""
    num = (1.0 - q) * (c.num[0] + c.num[1] * q + c.num[2] * q * q)
    den = 1.0 + c.den[1] * q + c.den[2] * q**2 + c.den[3] * q**3
    return num / den


def open_loop_response(model: LoopModel, w: np.ndarray) -> np.ndarray:
    """H(e^{jw ts}): T_ctrl -> T_gear_hat with the loop opened at T_ctrl. It does not depend on
    G_c, so a design computes it once per plant and scores candidates with G_c alone."""
    return resolvent(model.Ao, model.Bo, model.Co, np.exp(1j * np.asarray(w) * model.ts))


def loop_transfer(model: LoopModel, w: np.ndarray) -> np.ndarray:
    """L(e^{jw ts}) = G_c * H with H: T_ctrl -> T_gear_hat (loop opened at T_ctrl)."""
    return controller_response(model.ps, w) * open_loop_response(model, w)


def margin_grid(ts: float, n_freq: int = 2000) -> np.ndarray:
    """The frequencies (rad/s) margins are evaluated on: linear from ~0 to Nyquist."""
    return np.linspace(1e-3, math.pi / ts, n_freq)


def modulus_margin(model: LoopModel, n_freq: int = 2000) -> float:
    """min over frequency of |1 - L|: T_ctrl is added to the driver's demand (positive
    feedback), so the return difference is 1 - L and the sensitivity 1/(1 - L)."""
    return float(np.min(np.abs(1.0 - loop_transfer(model, margin_grid(model.ts, n_freq)))))


def open_loop_transfer(ol: "OpenLoop", ps: ParameterSet, w: np.ndarray | None = None) -> np.ndarray:
    """L = G_c H of ``ps``'s controller on the open loop ``ol`` (built with ``ps``'s observer),
    on ``w`` (default :func:`margin_grid`)."""
    w = margin_grid(ps.sample_time_s) if w is None else w
    return controller_response(ps, w) * loop_response(ol, w)


# --- observer error dynamics -----------------------------------------------------------------


def has_load_estimate(ps: ParameterSet) -> bool:
    return any(g != 0.0 for g in ps.observer.L_load)


def observer_error_matrix(ps: ParameterSet, w2_weight: float = 1.0) -> np.ndarray:
    """Error dynamics of the observer as implemented, on the nominal model in contact:
    [e_w1, e_w2, e_dphi, (e_T_load,) e_w2(k-1), .., e_w2(k-N)] — the ring holds past *estimates*,
    so the delayed error is that of the estimate made N ticks ago, never corrected afterwards.
    The load error is a state only when the set has a load estimate (else it is not corrected,
    and :func:`observer_load_bias` gives its effect). ``w2_weight`` weights the w2 error (0: a
    tick without a frame of an observer designed for frames)."""
    o = ps.observer
    ts, N = ps.sample_time_s, o.delay_samples
    C = o.stiffness_Nm_per_rad
    L = np.asarray(o.L)
    Ll = o.L_load
    m = 4 if has_load_estimate(ps) else 3
    n = m + N
    # the map applied to every unit error at once: row i of E is the error's component i
    # over the n unit vectors (the columns of A); elementwise the same operations in the same
    # order as on one error vector, so the same bits as the map applied column by column
    E = np.eye(n)
    e1 = E[0]
    e2 = w2_weight * (E[m - 1 + N] if N > 0 else E[1])
    eL = E[3] if m == 4 else np.zeros(n)
    A = np.empty((n, n))
    A[0] = E[0] - ts / o.J1_kgm2 * C * E[2] - L[0, 0] * e1 - L[0, 1] * e2
    A[1] = E[1] + ts / o.J2_kgm2 * (C * E[2] - eL) - L[1, 0] * e1 - L[1, 1] * e2
    A[2] = E[2] + ts / 2.0 * (A[0] - A[1] + E[0] - E[1]) - L[2, 0] * e1 - L[2, 1] * e2
    if m == 4:
        A[3] = eL - Ll[0] * e1 - Ll[1] * e2
    if N > 0:  # the ring: the estimate's w2 error enters, the oldest leaves
        A[m] = E[1]
        A[m + 1 :] = E[m : m - 1 + N]
    return A


def observer_load_bias(ps: ParameterSet) -> float:
    """Steady-state error of T_gear_hat per Nm of a constant load torque on J2, which the
    observer's model does not have (seed eq. 2 has no T_load): |C e_dphi| for the error
    dynamics of :func:`observer_error_matrix` driven by the load; inf if they are unstable."""
    o = ps.observer
    ts = ps.sample_time_s
    if observer_spectral_radius(ps) >= 1.0:
        return math.inf
    A = observer_error_matrix(ps)
    b = np.zeros(A.shape[0])
    b[1] = -ts / o.J2_kgm2  # the true w2 slows by ts/J2 per Nm of load, its estimate does not
    b[2] = -ts / 2.0 * b[1]  # and the trapezoid of dphi sees it
    P = frame_period(ps)
    if P == 1:
        e = np.linalg.solve(np.eye(A.shape[0]) - A, b)
        return float(abs(o.stiffness_Nm_per_rad * e[2]))
    # frames: the periodic steady state (from the arrival tick: e' = A e + b, then P - 1 ticks
    # of A0 e + b), the error averaged over the period's ticks
    A0 = observer_error_matrix(ps, 0.0)
    Phi, c = A, b.copy()
    for _ in range(P - 1):
        Phi, c = A0 @ Phi, A0 @ c + b
    e = np.linalg.solve(np.eye(A.shape[0]) - Phi, c)  # the error at an arrival tick
    total = 0.0
    for j in range(P):
        total += e[2]
        e = (A if j == 0 else A0) @ e + b
    return float(abs(o.stiffness_Nm_per_rad * total / P))


def observer_spectral_radius(ps: ParameterSet) -> float:
    """Largest |eigenvalue| of the observer's error dynamics per tick (of a frame period's map,
    as a rate per tick, for an observer designed for frames)."""
    A = observer_error_matrix(ps)
    P = frame_period(ps)
    if P == 1:
        return float(np.max(np.abs(np.linalg.eigvals(A))))
    Phi = A @ np.linalg.matrix_power(observer_error_matrix(ps, 0.0), P - 1)
    return float(np.max(np.abs(np.linalg.eigvals(Phi)))) ** (1.0 / P)


# --- python-control ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ControlSystems:
    """The loop as python-control systems, discrete with ``dt = ts``, inputs and outputs named:

    - ``plant``: ``T_ref`` -> ``w1``, ``w2``, ``w2_meas`` (through the CAN delay line),
      ``T_gear``, ``T_mot`` (the design model in contact, its motor loop, the delay);
    - ``observer``: ``w1``, ``w2_meas``, ``T_mot`` -> ``T_gear_hat`` (with its ring of past
      estimates, as the kernel runs it);
    - ``Gc``: ``T_gear_hat`` -> ``T_ctrl``, a transfer function with its zero at z = 1;
    - ``H``: ``T_ctrl`` -> ``T_gear_hat``, the loop opened at the controller's output;
    - ``loop``: ``-G_c H`` at that cut, in python-control's negative-feedback convention (the
      damping loop feeds back positively: T_ctrl is added to the driver's demand, so
      ``control.stability_margins(loop)`` reads the project's margins, its stability margin
      the modulus margin min |1 - G_c H|);
    - ``closed``: ``T_driver`` -> ``T_gear``, ``T_gear_hat``, ``T_ctrl`` with the loop closed.

    For a set whose observer corrects with w2 at frames every ``frames`` = P > 1 ticks the loop
    is periodic, not time-invariant: these systems are then its average over a frame period
    (the w2 error weighted 1/P every tick, the model the convex design shapes), and ``period``
    is the closed loop exactly over one period (``dt = P ts``: T_driver held over it, sampled at
    the tick of a frame's arrival), whose poles are the P-th powers of the per-tick poles that
    decide stability and damping (:func:`lifted_poles`, the gate's). For P = 1, ``period`` is None.

    A set's w2 deadband (``ObserverParams.w2_deadband_depth`` beta > 0) is a nonlinearity: these
    systems take the w2 error whole (the deadband's gain 1, as for errors beyond it); the
    dead-zone check also judges the loop at the gains 1 - beta/2 and 1 - beta.
    """

    plant: object
    observer: object
    Gc: object
    H: object
    loop: object
    closed: object
    frames: int = 1
    period: object = None


def control_systems(ps: ParameterSet, plant: PlantLinear, gear_row: np.ndarray) -> ControlSystems:
    """:class:`ControlSystems` of ``ps`` on ``plant`` (``gear_row``: T_gear on the plant state,
    :func:`cognitive.design.frequency.gear_torque_row`), from the same tick map as every other
    model here."""
    import control

    ts = ps.sample_time_s
    N = ps.observer.delay_samples
    nx, nd, no, nr, nc = _sizes(N, has_load_estimate(ps))
    ol = open_loop(plant, ps)
    n = ol.A.shape[0]
    p = slice(0, nx + nd)
    o = slice(nx + nd, n)
    iw2m = nx + nd - 1 if N > 0 else 1  # the delayed w2 the observer reads
    Cp = np.zeros((5, nx + nd))
    Cp[0, 0], Cp[1, 1], Cp[2, iw2m], Cp[4, 3] = 1.0, 1.0, 1.0, 1.0
    Cp[3, :nx] = gear_row
    plant_sys = control.ss(ol.A[p, p], ol.B[p].reshape(-1, 1), Cp, np.zeros((5, 1)), ts, inputs=["T_ref"],
                           outputs=["w1", "w2", "w2_meas", "T_gear", "T_mot"], name="plant")  # fmt: skip
    obs = control.ss(ol.A[o, o], ol.A[o][:, [0, iw2m, 3]], ol.C[o].reshape(1, -1), np.zeros((1, 3)), ts,
                     inputs=["w1", "w2_meas", "T_mot"], outputs=["T_gear_hat"], name="observer")  # fmt: skip
    c = ps.controller
    num = np.polymul([1.0, -1.0], c.num)  # (z - 1)(n0 z^2 + n1 z + n2) / (z^3 + a1 z^2 + a2 z + a3)
    Gc = control.tf(num, list(c.den), ts, inputs=["T_gear_hat"], outputs=["T_ctrl"], name="Gc")
    H = control.ss(ol.A, ol.B.reshape(-1, 1), ol.C.reshape(1, -1), [[0.0]], ts, inputs=["T_ctrl"],
                   outputs=["T_gear_hat"], name="H")  # fmt: skip
    Ac, Bc, Cc, Dc = controller_state_space(c)
    gc_ss = control.ss(Ac, Bc.reshape(-1, 1), Cc.reshape(1, -1), [[Dc]], ts)
    loop = control.ss(-1.0 * control.series(H, gc_ss), name="loop")
    lm = loop_model(plant, ps)
    C_cl = np.zeros((3, lm.A.shape[0]))
    C_cl[0, :nx] = gear_row
    C_cl[1, :n] = ol.C
    C_cl[2, :n] = Dc * ol.C
    C_cl[2, n:] = Cc
    outputs = ["T_gear", "T_gear_hat", "T_ctrl"]
    closed = control.ss(lm.A, lm.B.reshape(-1, 1), C_cl, np.zeros((3, 1)), ts, inputs=["T_driver"], outputs=outputs,
                        name="closed")  # fmt: skip
    period = None
    if lm.frames > 1:  # the ticks between arrivals, then the arrival (lifted_poles' product)
        M_arrival, M_between = lm.A_frames
        Phi, Bp = np.eye(lm.A.shape[0]), np.zeros(lm.A.shape[0])
        for M in [M_between] * (lm.frames - 1) + [M_arrival]:
            Phi, Bp = M @ Phi, M @ Bp + lm.B
        period = control.ss(Phi, Bp.reshape(-1, 1), C_cl, np.zeros((3, 1)), lm.frames * ts, inputs=["T_driver"],
                            outputs=outputs, name="period")  # fmt: skip
    return ControlSystems(plant_sys, obs, Gc, H, loop, closed, lm.frames, period)


def controller_from_tf(tf, ts: float, tol: float = 1e-9):
    """A :class:`controller.params.DampingController` from a python-control transfer function
    G_c(z) (discrete, ``dt = ts``, SISO, a denominator of degree 3 at most, monic after
    normalisation, and the zero at z = 1 the structure needs: |num(1)| <= ``tol`` sum|num|)."""
    import control

    from controller.params import DampingController

    if not isinstance(tf, control.TransferFunction):
        raise ValueError(f"G_c must be a control.TransferFunction, got {type(tf).__name__}")
    if tf.ninputs != 1 or tf.noutputs != 1:
        raise ValueError(f"G_c must be SISO, got {tf.ninputs} inputs and {tf.noutputs} outputs")
    if not tf.isdtime(strict=True) or abs(float(tf.dt) - ts) > 1e-12 * ts:
        raise ValueError(f"G_c must be discrete with dt = {ts:g} s, got dt = {tf.dt}")
    num = np.trim_zeros(np.atleast_1d(np.asarray(tf.num[0][0], dtype=float)), "f")
    den = np.trim_zeros(np.atleast_1d(np.asarray(tf.den[0][0], dtype=float)), "f")
    if den.size > 4 or num.size > den.size:
        raise ValueError(f"G_c must be proper with a denominator of degree 3 at most, got num {num}, den {den}")
    num, den = num / den[0], den / den[0]
    # over z^3 + a1 z^2 + a2 z + a3: a denominator of degree d < 3 and the numerator both times z^(3 - d)
    extra = np.zeros(4 - den.size)
    num = np.r_[np.zeros(den.size - num.size), num, extra]  # in powers z^3 .. z^0
    den = np.r_[den, extra]  # in powers of z^-1: 1, a1, a2, a3
    if abs(num.sum()) > tol * max(np.abs(num).sum(), 1e-300):
        raise ValueError(f"G_c(1) = {num.sum() / den.sum():.3g}: the damping controller needs its zero at z = 1 "
                         "(no effect on the stationary torque)")  # fmt: skip
    q, r = np.polydiv(num, [1.0, -1.0])  # num = (z - 1) q
    q = np.r_[np.zeros(3 - q.size), q] if q.size < 3 else q[-3:]
    return DampingController(num=tuple(float(v) for v in q), den=tuple(float(v) for v in den))
