"""The design methods: a complete parameter set for a model, as a :class:`DesignResult`.

- ``evolution``: :func:`design_parameter_set`, observer and G_c in one differential-evolution search;
- ``convex``: :func:`design_convex`, the convex-concave iteration of :mod:`cognitive.convex`;
- ``best``: :func:`design_best`, both, and the better.

(``pareto``, the multi-objective design, is :func:`cognitive.pareto.design_pareto`.)
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from cognitive import linear as lin
from cognitive.blas import single_threaded
from cognitive.convex import ConvexTargets, designer_for
from cognitive.design.frequency import reference_weight
from cognitive.design.observer import default_kalman_gains, kalman_observer_candidates
from cognitive.design.records import (DesignResult, DesignTargets, NominalPlant, parameter_set_id, template_set,
                                      uncertainty_corners, with_min_damping, with_parts)  # fmt: skip
from cognitive.design.report import design_report
from cognitive.design.search import design_controller
from controller.params import DampingController, Envelope

__all__ = ["design_parameter_set", "design_convex", "design_best"]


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
) -> DesignResult:
    """A parameter set by the convex fixed-order design (:mod:`cognitive.convex`): the observer
    ``L`` (default: the steady-state Kalman gains of :func:`default_kalman_gains`), G_c from
    the convex-concave iteration over the nominal plant and, if ``robust``, the uncertainty
    corners, started from ``start`` (e.g. the active set's controller; default: no control).
    ``designer`` is a built :class:`cognitive.convex.ConvexDesigner` for as many plants (None:
    the one of :func:`cognitive.convex.designer_for`, built once per process): re-designs with it only re-solve.

    The iteration is local, and where it ends depends on the reference mode's damping
    ``zeta_ref``: with several values each is run and the design with the best drive-train
    damping on the nominal plant (among those meeting the nominal modulus margin, if any) is
    kept. A re-design from the active controller needs one (that of the active design).

    Returns
    -------
    DesignResult
        Method ``convex``; ``diagnostics["convex"]``: the iteration's
        :class:`cognitive.convex.ConvexResult` (with the reference damping chosen).
    """

    targets = targets or ConvexTargets()
    plants = [nominal] + (uncertainty_corners(nominal) if robust else [])
    # the iteration needs a stabilising start; an undamped model leaves the loop without control
    # marginally stable, so the design plants get at least a modal damping of 0.5 % (the
    # report is on the plants as given)
    report_plants = plants
    plants = [with_min_damping(q, 0.005) for q in plants]
    if designer is None:
        designer = designer_for(ts, len(plants))
    if designer.n_plants != len(plants) or designer.ts != ts:
        raise ValueError(f"the designer was built for {designer.n_plants} plants at ts = {designer.ts}; "
                         f"this design has {len(plants)} at ts = {ts}")
    if L is None:
        L = default_kalman_gains(nominal, ts, delay_samples, w1_noise_rad_s, w2_noise_rad_s)
    base = with_parts(template_set(nominal, ts, delay_samples), L=L)
    ols = [lin.open_loop(q.linear(ts), base) for q in plants]

    def response(f_hz):
        return np.array([lin.loop_response(ol, 2.0 * math.pi * f_hz) for ol in ols])

    def stable(c: DampingController) -> bool:
        return all(lin.stability_radius(np.linalg.eigvals(lin.closed_loop_matrix(ol, c))) < 1.0 for ol in ols)

    if start is not None and not stable(start):
        start = None  # the active controller does not stabilise the new plants: start from none
    w0 = 2.0 * math.pi * nominal.f0_hz
    names = {"nominal": nominal} | {f"corner{i}": q for i, q in enumerate(report_plants[1:])}
    best = None
    for zr in (zeta_ref,) if np.isscalar(zeta_ref) else tuple(zeta_ref):

        def weight(f_hz, zr=float(zr)):
            return np.array([reference_weight(q, ts, 2.0 * math.pi * f_hz, zr) for q in plants])

        res = designer.design(response, weight, nominal.f0_hz, targets, start=start, check=stable,
                              gain_scale=(1.0 + nominal.J1_kgm2 / nominal.J2_kgm2) / (w0 * ts),
                              bisection_steps=4 if start is not None else 5, max_iter=4 if start is not None else 15)  # fmt: skip
        ps = with_parts(base, controller=res.controller)
        ps = ps.model_copy(update={"observer": ps.observer.model_copy(update={"backlash_half_width_rad": 0.0})})
        if envelope is not None:
            ps = ps.model_copy(update={"envelope": envelope})
        # the report on the plants as given (the design plants may have had damping added)
        same = all(a is b for a, b in zip(report_plants, plants))
        rep = design_report(ps, names, ols if same else None)
        score = (rep.modulus_margin[0] >= targets.min_modulus_margin - 0.005, rep.drive_train_damping[0])
        if best is None or score > best[0]:
            best = (score, float(zr), ps, rep, res)
    _, zr, ps, rep, res = best
    prov = (f"cognitive.design.design_convex: nominal {nominal}, ts {ts}, delay {delay_samples}, robust={robust}, "
            f"{targets}, zeta_ref {zr} of {zeta_ref}; {res.iterations} iterations, {res.solves} solves, {res.status}")
    ps = ps.model_copy(update={"id": parameter_set_id(ps), "provenance": prov})
    return DesignResult(ps, rep, "convex", {"convex": replace(res, zeta_ref=zr)})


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
    out = [design_parameter_set(nominal, ts, delay_samples, envelope=envelope, maxiter=maxiter, seed=seed),
           design_convex(nominal, ts, delay_samples, designer=designer, envelope=envelope)]
    best = max(out, key=lambda r: (r.report.modulus_margin[0] >= min_modulus_margin - 0.005, r.report.drive_train_damping[0]))
    return DesignResult(best.parameter_set, best.report, "best", {"chosen": best.method, "designs": tuple(out)})
