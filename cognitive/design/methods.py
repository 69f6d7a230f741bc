"""The design methods: a complete parameter set for a model, as a :class:`DesignResult`.

- ``evolution``: :func:`design_parameter_set`, observer and G_c in one differential-evolution search;
- ``convex``: :func:`design_convex`, the convex-concave iteration of :mod:`cognitive.convex`;
- ``best``: :func:`design_best`, both, and the better.

(``pareto``, the multi-objective design, is :func:`cognitive.pareto.design_pareto`.)
"""

from __future__ import annotations

import functools
import inspect
import math
import os
import pickle
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np

from cognitive import linear as lin
from cognitive.blas import single_threaded
from cognitive.delay import LONG_DELAY_TICKS, LongDelayWarning, long_delay_said, warn_long_delay
from cognitive.convex import ConvexTargets, designer_for, quiet_solver
from cognitive.design.dead_zone import MIN_DAMPING, DeadZoneCheck, screen_observers
from cognitive.design.frequency import NoiseFigure, ShaftNoise, reference_weight
from cognitive.design.observer import default_kalman_gains, kalman_observer_candidates
from cognitive.design.records import (DesignResult, DesignTargets, NominalPlant, parameter_set_id, template_set,
                                      uncertainty_corners, with_corners, with_min_damping, with_parts)  # fmt: skip
from cognitive.design.report import design_report
from cognitive.design.search import design_controller
from controller.params import DampingController, Envelope

__all__ = ["design_parameter_set", "design_convex", "design_best", "observer_gains", "screened_observers",
           "DampingInfeasibleWarning", "LongDelayWarning", "GOOD_DAMPING", "LONG_DELAY_TICKS", "clear_design_memo",
           "DESIGN_MEMO_SIZE"]

#: a convex design that meets the dead-zone condition and the margin with at least this damping
#: of the drive-train mode ends the search over observers
GOOD_DAMPING = 0.5


class DampingInfeasibleWarning(UserWarning):
    """A design could not meet the dead-zone condition: damping this drive train with it would
    add oscillation (the report's notes say by how much)."""


@single_threaded
def design_parameter_set(
    nominal: NominalPlant,
    ts: float,
    delay_samples: int,
    *,
    envelope: Envelope | None = None,
    robust: bool = True,
    targets: DesignTargets = DesignTargets(),
    w1_noise_rad_s: float = 0.05,
    w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
    seed: int = 0,
    maxiter: int = 40,
) -> DesignResult:
    """A complete parameter set for ``nominal``: the observer chosen among the Kalman gains of
    :func:`kalman_observer_candidates` and G_c (:func:`design_controller`) in one search,
    over the uncertainty corners when ``robust``; envelope, an id derived from the content and a
    provenance string; with its design report (method ``evolution``; diagnostics: the observer
    chosen among how many, the search's objective)."""
    warn_long_delay(delay_samples, ts)
    Ls = kalman_observer_candidates(nominal, ts, delay_samples, w1_noise_rad_s, w2_noise_rad_s,
                                    max_load_bias=targets.max_observer_load_bias)
    if targets.observers != "both":
        Ls = [x for x in Ls if (x.shape[0] == 4) == (targets.observers == "load")]
    if not Ls:
        raise ValueError(f"no stable {targets.observers!r} observer for {nominal} with a delay of {delay_samples}"
                         f" ticks and a load bias of at most {targets.max_observer_load_bias}")
    corners = uncertainty_corners(nominal) if robust else None
    found = design_controller(nominal, ts, Ls, delay_samples, corners=corners, targets=targets,
                              w2_noise_rad_s=w2_noise_rad_s, seed=seed, maxiter=maxiter)
    c, obj, i = found.controller, found.objective, found.observer_index
    ps = with_parts(template_set(nominal, ts, delay_samples, L=Ls[i]), controller=c)
    if targets.observer_backlash == "none":
        ps = ps.model_copy(update={"observer": ps.observer.model_copy(update={"backlash_half_width_rad": 0.0})})
    if envelope is not None:
        ps = ps.model_copy(update={"envelope": envelope})
    pid = parameter_set_id(ps)
    prov = (f"cognitive.design.design_parameter_set: nominal {nominal}, ts {ts}, delay {delay_samples}, "
            f"robust={robust}, {targets}, seed={seed}, maxiter={maxiter}; Kalman observer {i} of {len(Ls)}, "
            f"radius {lin.observer_spectral_radius(ps):.4f}; objective {obj:.4f}")
    ps = ps.model_copy(update={"id": pid, "provenance": prov})
    plants = {"nominal": nominal}
    if robust:
        plants.update({f"corner{i}": p for i, p in enumerate(uncertainty_corners(nominal))})
    return DesignResult(ps, design_report(ps, plants, w2_noise_rad_s=w2_noise_rad_s), "evolution",
                        {"observer_index": i, "observers": len(Ls), "objective": obj})


def observer_gains(ps) -> np.ndarray:
    """The observer gains of a parameter set as the design takes them: 3x2, or 4x2 with a load
    estimate."""
    L = np.asarray(ps.observer.L, dtype=float)
    return np.vstack([L, ps.observer.L_load]) if lin.has_load_estimate(ps) else L


@single_threaded
def screened_observers(nominal: NominalPlant, ts: float, delay_samples: int, targets: ConvexTargets | None = None,
                       robust: bool = True, w1_noise_rad_s: float = 0.05, w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
                       frames: int = 1) -> tuple[list[tuple[int, np.ndarray, DampingController]], int]:
    """The Kalman gains of :func:`kalman_observer_candidates` that
    :func:`cognitive.design.dead_zone.screen_observers` ranks best for ``nominal`` (and its
    corners if ``robust``) under ``targets`` (default :class:`ConvexTargets`): ([(index, gains,
    the reference damper to start from)], best first; the number of candidates). ``frames``: the
    w2 frame period (ticks) the observers are designed for."""
    targets = targets or ConvexTargets()
    plants = with_corners(nominal) if robust else {"nominal": nominal}
    margins = (targets.min_modulus_margin,) + (targets.corner_modulus_margin,) * (len(plants) - 1)
    Ls = kalman_observer_candidates(nominal, ts, delay_samples, w1_noise_rad_s, w2_noise_rad_s, frame_period_samples=frames)
    starts = screen_observers(nominal, ts, delay_samples, Ls, plants, margins, targets.max_out_of_band_sensitivity,
                              targets.band_factor, _max_noise(nominal, targets, w2_noise_rad_s), w2_noise_rad_s,
                              frames=frames, max_shaft_noise=targets.max_shaft_noise)  # fmt: skip
    return [(s.index, Ls[s.index], s.controller) for s in starts], len(Ls)


def _max_noise(nominal: NominalPlant, targets: ConvexTargets, w2_noise_rad_s: float) -> float | None:
    """``targets.max_effort`` in Nm: in units of J1 w0 sigma_w2."""
    sigma_ref = nominal.J1_kgm2 * 2.0 * math.pi * nominal.f0_hz * max(w2_noise_rad_s, 1e-9)
    return None if targets.max_effort is None else targets.max_effort * sigma_ref


#: how many convex designs :func:`design_convex` keeps per process
DESIGN_MEMO_SIZE = 64
_DESIGN_MEMO: dict = {}
_MEMO_LOCK = threading.Lock()


def clear_design_memo() -> None:
    """Forget the convex designs kept by :func:`design_convex` (tests of its determinism)."""
    with _MEMO_LOCK:
        _DESIGN_MEMO.clear()


def _memo_key(args: dict) -> bytes:
    """What a convex design depends on, as bytes: its arguments (gains as float64 arrays)."""
    L = args["L"]
    args = dict(args, L=None if L is None else np.asarray(L, dtype=float).tobytes() + bytes(np.shape(L)),
                zeta_ref=tuple(float(z) for z in np.atleast_1d(args["zeta_ref"])), ts=float(args["ts"]),
                delay_samples=int(args["delay_samples"]))  # fmt: skip
    return pickle.dumps(sorted(args.items()), protocol=5)


def _kept(design):
    """``design`` (:func:`design_convex`) with its memo: a design asked again with the same
    arguments is the kept one (not with a caller's ``designer``: its problem solves), and the
    warnings of the design, the long delay's and the dead-zone condition's, said on every call."""
    sig = inspect.signature(design)

    @functools.wraps(design)
    def kept(*args, **kwargs):
        a = sig.bind(*args, **kwargs)
        a.apply_defaults()
        a = a.arguments
        warn_long_delay(a["delay_samples"], a["ts"])
        if a["designer"] is not None:
            out = design(*args, **kwargs)
        else:
            key = _memo_key(a)
            out = _DESIGN_MEMO.get(key)
            if out is None:
                out = design(*args, **kwargs)
                with _MEMO_LOCK:  # (designs may run on several threads)
                    while len(_DESIGN_MEMO) >= max(1, DESIGN_MEMO_SIZE):
                        _DESIGN_MEMO.pop(next(iter(_DESIGN_MEMO)))  # the oldest
                    _DESIGN_MEMO[key] = out
            out = replace(out, diagnostics=dict(out.diagnostics))  # (the caller's own dict)
        if a["dead_zone"] and not out.report.dead_zone["met"]:
            warnings.warn(out.report.notes[-1], DampingInfeasibleWarning, stacklevel=2)
        return out

    return kept


@_kept
@single_threaded
def design_convex(
    nominal: NominalPlant,
    ts: float,
    delay_samples: int,
    *,
    L=None,
    designer=None,
    targets=None,
    robust: bool = True,
    start: DampingController | None = None,
    zeta_ref: float | tuple[float, ...] = (0.7, 1.0, 1.4, 3.0),
    envelope: Envelope | None = None,
    w1_noise_rad_s: float = 0.05,
    w2_noise_rad_s: float = 0.5 / math.sqrt(12.0),
    dead_zone: bool = True,
    observers: int = 1,
    max_iter: int | None = None,
    frame_period_samples: int = 1,
) -> DesignResult:
    """A parameter set by the convex fixed-order design (:mod:`cognitive.convex`): G_c from the
    convex-concave iteration over the nominal plant and, if ``robust``, the uncertainty corners,
    with the observer ``L`` (default: chosen, see below), started from ``start`` (e.g. the
    active set's controller). ``designer`` is a built :class:`cognitive.convex.ConvexDesigner`
    for as many plants (None: the one of :func:`cognitive.convex.designer_for`, built once per
    process): re-designs with it only re-solve. ``max_iter``: iterations of each run (default
    15, or 4 from a ``start``: a re-design).

    With ``dead_zone`` (the default) the dead-zone condition of :mod:`cognitive.design.dead_zone`
    (stable, band modes damped >= 0.05 for the stiffness scaled by any kappa in 0.02 .. 1, on
    the plants) decides: from a start that holds it every candidate must hold it; from one
    that does not (no control: the plant's own damping) the path is free and its end is judged.
    Without ``L`` the observer is chosen with it in view: the Kalman gains of
    :func:`kalman_observer_candidates` ranked by :func:`cognitive.design.dead_zone.screen_observers`
    (what a reference damper reaches with each, :func:`screened_observers`), the design run
    from each of the ``observers`` best with its damper as the start (or ``start``), and with
    the default gains (:func:`default_kalman_gains`) from ``start``, in that order, until one
    meets the condition and the margin with a drive-train damping of :data:`GOOD_DAMPING`; of
    the runs the one that meets the condition, then the nominal modulus margin, with the best
    drive-train damping on the nominal plant is kept. Every candidate also holds
    ``targets.max_effort`` (T_ctrl noise from the wheel-speed quantisation; at least the
    start's). A design that does not meet the condition says so in its report (a note) and
    with a :class:`DampingInfeasibleWarning`: the OCM keeps damping off rather than switch it
    in (the validation gate refuses it). ``dead_zone=False``: the design without the condition
    (the default gains, nothing checked).

    The iteration is local, and where it ends depends on the reference mode's damping
    ``zeta_ref``: with several values each is run (and kept as above). A re-design from the
    active controller needs one (that of the active design).

    ``frame_period_samples`` P > 1: the wheel speed arrives in frames every P ticks; the set's
    observer corrects with it at arrivals only (``ObserverParams.w2_frame_period_samples``),
    its Kalman gains are those of the periodic filter, and stability, damping and the dead-zone
    condition are judged on the loop over a frame period (:func:`cognitive.linear.lifted_poles`);
    the frequency responses the iteration shapes are those of the loop averaged over a period.
    With a given ``L`` the frame period is that of the gains' design (the caller's).

    The design is deterministic (the same arguments give the same bits in a fresh process, after
    other designs, on any thread count: tests/ocm/test_determinism.py), so without a ``designer``
    the last :data:`DESIGN_MEMO_SIZE` designs are kept per process by their arguments and a design
    asked again is the kept one (the CLI's design and the run's, a fleet's vehicles on one
    model, a notebook); its warnings are said again. :func:`clear_design_memo` forgets them.

    Returns
    -------
    DesignResult
        Method ``convex``; ``diagnostics["convex"]``: the iteration's
        :class:`cognitive.convex.ConvexResult` (with the reference damping chosen);
        ``diagnostics["observer"]``: how the observer was chosen.
    """

    targets = targets or ConvexTargets()
    report_plants = [nominal] + (uncertainty_corners(nominal) if robust else [])
    names = {"nominal": nominal} | {f"corner{i}": q for i, q in enumerate(report_plants[1:])}
    # the iteration needs a stabilising start; an undamped model leaves the loop without control
    # marginally stable, so the design plants get at least a modal damping of 0.5 % (the
    # report is on the plants as given)
    plants = [with_min_damping(q, 0.005) for q in report_plants]
    zrs = tuple(float(z) for z in ((zeta_ref,) if np.isscalar(zeta_ref) else zeta_ref))
    # the runs of the reference dampings are independent: without a designer given, each thread
    # of design_threads() gets one of its own (Clarabel releases the GIL while it solves)
    designers = [designer] if designer is not None else [designer_for(ts, len(plants), replica=j)
                                                         for j in range(min(len(zrs), design_threads()))]  # fmt: skip
    for d in designers:
        if d.n_plants != len(plants) or d.ts != ts:
            raise ValueError(f"the designer was built for {d.n_plants} plants at ts = {d.ts}; "
                             f"this design has {len(plants)} at ts = {ts}")
    max_noise = _max_noise(nominal, targets, w2_noise_rad_s)
    if max_iter is None:
        max_iter = 4 if start is not None else 15
    how = "given" if L is not None else "default"
    tries = []
    if L is None and dead_zone:
        found, n_obs = screened_observers(nominal, ts, delay_samples, targets, robust, w1_noise_rad_s, w2_noise_rad_s,
                                          frame_period_samples)  # fmt: skip
        tries = [(L_s, start if start is not None else c_s) for _, L_s, c_s in found[:observers]]
        how = f"screened: Kalman gains {[i for i, _, _ in found[:observers]]} of {n_obs}, then the default gains"
    if L is None:  # the default gains from the start given (or none): the design without the screen
        tries.append((default_kalman_gains(nominal, ts, delay_samples, w1_noise_rad_s, w2_noise_rad_s, frame_period_samples),
                      start))  # fmt: skip
    else:
        tries = [(L, start)]
    w0 = 2.0 * math.pi * nominal.f0_hz
    best = None
    for run, (L_i, start_i) in enumerate(tries, 1):
        base = with_parts(template_set(nominal, ts, delay_samples, frames=frame_period_samples), L=L_i)
        ols = [lin.open_loop(q.linear(ts), base) for q in plants]
        # the runs are scored on the nominal plant as given (the design plants may have had
        # damping added); the report of the one kept below
        pl0 = nominal.linear(ts)
        ol0 = ols[0] if report_plants[0] is plants[0] else lin.open_loop(pl0, base)

        def response(f_hz, ols=ols):
            return np.array([lin.loop_response(ol, 2.0 * math.pi * f_hz) for ol in ols])

        def stable(c: DampingController, ols=ols) -> bool:
            return all(lin.stability_radius(lin.loop_poles(ol, c)) < 1.0 for ol in ols)

        if start_i is not None and not stable(start_i):
            start_i = None  # the active controller does not stabilise the new plants: start from none
        c0 = start_i or DampingController(num=(0.0, 0.0, 0.0), den=(1.0, 0.0, 0.0, 0.0))
        dz = DeadZoneCheck(base, names) if dead_zone else None
        # from a start that holds the condition every step holds it; from one that does not
        # (no control: the plant's own damping) the path is free and the end is judged
        hold = dz is not None and dz(c0).met
        noise = NoiseFigure(ols[0], w2_noise_rad_s)
        noise_cap = None if max_noise is None else max(max_noise, 1.001 * noise(c0))
        shaft = ShaftNoise(ols[0], plants[0], noise)
        shaft_cap = None if targets.max_shaft_noise is None else max(targets.max_shaft_noise, 1.001 * shaft(c0))

        def check(c: DampingController, ols=ols, dz=dz, hold=hold, noise=noise, noise_cap=noise_cap, shaft=shaft,
                  shaft_cap=shaft_cap) -> bool:  # fmt: skip
            if noise_cap is not None and noise(c) > noise_cap:
                return False
            if shaft_cap is not None and shaft(c) > shaft_cap:
                return False
            return stable(c, ols) and (not hold or dz.holds(c))

        def one(zr: float, designer, base=base, response=response, check=check, start_i=start_i, ol0=ol0, pl0=pl0,
                dz=dz):  # fmt: skip
            """The iteration with the reference damping ``zr`` on ``designer``: (score, set, result)."""

            def weight(f_hz):
                return np.array([reference_weight(q, ts, 2.0 * math.pi * f_hz, zr) for q in plants])

            res = designer.design(response, weight, nominal.f0_hz, targets, start=start_i, check=check,
                                  gain_scale=(1.0 + nominal.J1_kgm2 / nominal.J2_kgm2) / (w0 * ts),
                                  bisection_steps=4 if max_iter <= 4 else 5, max_iter=max_iter)  # fmt: skip
            ps = with_parts(base, controller=res.controller)
            ps = ps.model_copy(update={"observer": ps.observer.model_copy(update={"backlash_half_width_rad": 0.0})})
            if envelope is not None:
                ps = ps.model_copy(update={"envelope": envelope})
            margin = float(np.min(np.abs(1.0 - lin.open_loop_transfer(ol0, ps))))
            damping = float(lin.damping_ratio(lin.drive_train_mode(pl0, ps, ol=ol0), ts))
            score = (dz is None or dz.holds(res.controller), margin >= targets.min_modulus_margin - 0.005, damping)
            return score, ps, res

        for zr, (score, ps, res) in zip(zrs, _each(one, zrs, designers)):
            if best is None or score > best[0]:
                best = (score, zr, ps, res, ols, run)
        if best[0][0] and best[0][1] and best[0][2] >= GOOD_DAMPING:
            break  # the condition, the margin and a well damped mode: the next observer is not needed
    _, zr, ps, res, ols, kept = best
    if len(tries) > 1:
        how += f"; {run} run, kept: {'the default gains' if kept == len(tries) else 'screened'}"
    same = all(a is b for a, b in zip(report_plants, plants))
    rep = design_report(ps, names, ols if same else None)
    if dead_zone and not rep.dead_zone["met"]:
        msg = (f"no design for {nominal} with a delay of {delay_samples} ticks holds the dead-zone condition (stable, "
               f"band modes damped >= {MIN_DAMPING} for the stiffness scaled by any kappa in 0.02 .. 1): "
               f"worst damping {min(rep.dead_zone['min_damping']):.3f}, radius {max(rep.dead_zone['radius']):.5f}; "
               f"damping this drive train would add oscillation at the backlash")  # fmt: skip
        rep = replace(rep, notes=rep.notes + (msg,))  # (the last note: design_convex warns with it)
    prov = (f"cognitive.design.design_convex: nominal {nominal}, ts {ts}, delay {delay_samples}, "
            f"frames every {frame_period_samples} ticks, robust={robust}, "
            f"{targets}, zeta_ref {zr} of {zeta_ref}, dead_zone={dead_zone}, observer {how}; {res.iterations} iterations, "
            f"{res.solves} solves, {res.status}")  # fmt: skip
    ps = ps.model_copy(update={"id": parameter_set_id(ps), "provenance": prov})
    return DesignResult(ps, rep, "convex", {"convex": replace(res, zeta_ref=zr), "observer": how})


def design_threads() -> int:
    """Threads the convex design runs its reference dampings on: the CPUs this process may use,
    at most 4 (``OCM_DESIGN_THREADS`` overrides; 1: one after the other). The result does not
    depend on it (tests/cognitive/test_convex.py)."""
    env = os.environ.get("OCM_DESIGN_THREADS", "").strip()
    if env:
        if not env.isdigit() or int(env) < 1:
            raise ValueError(f"OCM_DESIGN_THREADS must be a whole number >= 1, got {env!r}")
        return int(env)
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(4, n))


def _each(fn, zrs: tuple[float, ...], designers: list) -> list:
    """``fn(zr, designer)`` for every ``zr``, in order: one after the other on one designer, or
    the runs dealt round-robin to the designers, each designer's runs one after the other on a
    thread of its own (a designer is never used by two runs at once), inside
    :func:`cognitive.convex.quiet_solver` for the runs' threads."""
    if len(designers) == 1:
        return [fn(z, designers[0]) for z in zrs]
    n = len(designers)

    def chunk(j):
        return [fn(z, designers[j]) for z in zrs[j::n]]

    with quiet_solver(), ThreadPoolExecutor(n, thread_name_prefix="ocm-design") as ex:
        parts = list(ex.map(chunk, range(n)))
    out = [None] * len(zrs)
    for j, part in enumerate(parts):
        out[j::n] = part
    return out


@single_threaded
def design_best(nominal: NominalPlant, ts: float, delay_samples: int, *, envelope: Envelope | None = None,
                min_modulus_margin: float = 0.5, designer=None, maxiter: int = 40, seed: int = 0) -> DesignResult:
    """Both designs, :func:`design_parameter_set` (observer and G_c by differential evolution)
    and :func:`design_convex` (the convex iteration), and the one with the better drive-train
    damping on the nominal plant among those holding ``min_modulus_margin`` there (each method
    is local and misses on some plants the other meets).

    Returns
    -------
    DesignResult
        Method ``best``; ``diagnostics["chosen"]``: the design taken (``evolution`` or
        ``convex``), ``diagnostics["designs"]``: both designs' results.
    """
    warn_long_delay(delay_samples, ts)  # once for both designs
    with long_delay_said():
        out = [design_parameter_set(nominal, ts, delay_samples, envelope=envelope, maxiter=maxiter, seed=seed),
               design_convex(nominal, ts, delay_samples, designer=designer, envelope=envelope)]
    best = max(out, key=lambda r: (r.report.modulus_margin[0] >= min_modulus_margin - 0.005, r.report.drive_train_damping[0]))
    return DesignResult(best.parameter_set, best.report, "best", {"chosen": best.method, "designs": tuple(out)})
