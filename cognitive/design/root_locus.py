"""The seed's root-locus design: its literal structure of zeros and poles, the gain picked along
the locus."""

from __future__ import annotations

import math

import numpy as np

from cognitive import linear as lin
from cognitive.blas import single_threaded
from cognitive.design.records import NominalPlant, template_set, with_parts
from controller.params import DampingController, controller_from_zpk

__all__ = ["controller_matched", "design_root_locus"]


def controller_matched(zeros_s, poles_s, gain: float, ts: float) -> DampingController:
    """G_c from s-plane zeros and poles by the matched pole-zero mapping z = exp(s ts). The
    zero at s = 0 is the structural one (z = 1 exactly); give the two others and three poles."""
    zs = np.exp(np.asarray(zeros_s, dtype=complex) * ts)
    ps_ = np.exp(np.asarray(poles_s, dtype=complex) * ts)
    return controller_from_zpk(zs, ps_, gain)


@single_threaded
def design_root_locus(
    nominal: NominalPlant,
    ts: float,
    L: np.ndarray,
    delay_samples: int,
    *,
    min_modulus_margin: float = 0.5,
    zeros_rel=(-0.2, -0.5),
    poles_rel=(-5.0, -6.0, -8.0),
    gains: np.ndarray | None = None,
) -> tuple[DampingController, list[tuple[float, float, float]]]:
    """The seed's literal root-locus structure: besides the zero at the origin (z = 1), two
    real zeros close to the origin and three real poles far left in the s-plane (``*_rel`` in
    units of the first mode's omega_0, poles kept below 0.6/ts), mapped to z by matched
    pole-zero; the gain is picked along the locus as the one with the best drive-train damping
    whose modulus margin is at least ``min_modulus_margin``.

    Returns the controller and the scan [(gain, damping, margin), ...] (the trade-off of the
    seed: high gain, good damping, less robustness).
    """
    w0 = 2.0 * math.pi * nominal.f0_hz
    zs = [r * w0 for r in zeros_rel]
    ps_ = [max(r * w0, -0.6 / ts * (1.0 + 0.1 * j)) for j, r in enumerate(poles_rel)]
    base = template_set(nominal, ts, delay_samples, L=L)
    pl = nominal.linear(ts)
    unit = controller_matched(zs, ps_, 1.0, ts)
    # the loop seen by G_c does not depend on G_c: its frequency response once, on the grid of
    # lin.modulus_margin, so that the margins here are the same numbers
    w = np.linspace(1e-3, math.pi / ts, 2000)
    H = lin.open_loop_response(lin.loop_model(pl, base, gain=0.0), w)
    # gains relative to the one whose loop gain peaks at 1 (a lightly damped mode makes that
    # peak, and so the useful gains, span decades between plants)
    mag = float(np.max(np.abs(lin.controller_response(with_parts(base, controller=unit), w) * H)))
    gains = np.concatenate([-np.geomspace(1e-3, 10.0, 50), np.geomspace(1e-3, 10.0, 50)]) / mag if gains is None else gains
    ol = lin.open_loop(pl, base)
    z_open = lin.drive_train_mode(pl, base, steps=1)  # the open plant's mode (gain 0)
    scan = []
    best = None
    # the drive-train pole followed along the locus, for each sign from small gains up
    # (gains are visited in order of size, the pole taken nearest the previous one)
    order = sorted(range(len(gains)), key=lambda j: (np.sign(gains[j]), abs(gains[j])))
    tracked = {}
    for j in order:
        g = float(gains[j])
        c = controller_matched(zs, ps_, g, ts)
        z = lin.loop_poles(ol, c)
        prev = tracked.get(np.sign(g), z_open)
        zu = z[(z.imag >= 0) & (np.abs(z) > 1e-12)]
        zd = zu[np.argmin(np.abs(np.log(zu + 0j) - np.log(prev + 0j)))]
        tracked[np.sign(g)] = zd
        if lin.stability_radius(z) >= 1.0:
            continue
        zeta = float(lin.damping_ratio(zd, ts))
        mm = float(np.min(np.abs(1.0 - lin.controller_response(with_parts(base, controller=c), w) * H)))
        scan.append((g, zeta, mm))
        if mm >= min_modulus_margin and (best is None or zeta > best[1]):
            best = (g, zeta, mm, c)
    scan.sort()
    if best is None:
        raise ValueError(f"no gain of the literal structure reaches a modulus margin of {min_modulus_margin}")
    return best[3], scan
