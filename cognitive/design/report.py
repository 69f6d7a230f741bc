"""The design report: what a set achieves on each plant it is checked on."""

from __future__ import annotations

import math

import numpy as np

from cognitive import linear as lin
from cognitive.blas import single_threaded
from cognitive.design.dead_zone import DeadZoneCheck
from cognitive.design.frequency import NoiseFigure, ShaftNoise, band_poles, control_noise_rms, loop_margins
from cognitive.design.records import DesignReport, NominalPlant
from controller.params import ParameterSet

__all__ = ["control_noise_rms", "design_report"]


@single_threaded
def design_report(ps: ParameterSet, plants: dict[str, NominalPlant], open_loops=None,
                  w2_noise_rad_s: float = 0.5 / math.sqrt(12.0)) -> DesignReport:
    """Closed-loop poles, drive-train damping, band damping, margins, T_ctrl noise (for
    w2 noise of std ``w2_noise_rad_s``) and the dead-zone condition on each plant; ``open_loops``: the plants'
    :class:`cognitive.linear.OpenLoop` with ``ps``'s observer, if already built."""
    ts = ps.sample_time_s
    dd, df, bd, mm, mp, gm, pm, poles, noise, shaft = [], [], [], [], [], [], [], [], [], []
    for j, (name, p) in enumerate(plants.items()):
        pl = p.linear(ts)
        ol = lin.open_loop(pl, ps) if open_loops is None else open_loops[j]  # poles, locus, margins from it
        z = lin.loop_poles(ol, ps.controller)
        zd = lin.drive_train_mode(pl, ps, ol=ol)
        band = band_poles(z, ts)
        dd.append(float(lin.damping_ratio(zd, ts)))
        df.append(float(lin.mode_frequency_hz(zd, ts)))
        bd.append(float(np.min(lin.damping_ratio(band, ts))) if band.size else 1.0)
        m, g, ph = loop_margins(lin.open_loop_transfer(ol, ps))
        mm.append(m)
        gm.append(g)
        pm.append(ph)
        mp.append(lin.stability_radius(z))
        nf = NoiseFigure(ol, w2_noise_rad_s)
        noise.append(nf(ps.controller))
        shaft.append(ShaftNoise(ol, p, nf)(ps.controller))
        poles.append(tuple((round(float(f), 4), round(float(zeta), 4)) for f, zeta in
                           sorted(zip(lin.mode_frequency_hz(band, ts), lin.damping_ratio(band, ts)))))  # fmt: skip
    b = np.convolve([1.0, -1.0], ps.controller.num)
    params = tuple({"J1_kgm2": p.J1_kgm2, "J2_kgm2": p.J2_kgm2, "stiffness_Nm_per_rad": p.stiffness_Nm_per_rad,
                    "backlash_half_width_rad": p.backlash_half_width_rad, "f0_hz": p.f0_hz} for p in plants.values())  # fmt: skip
    return DesignReport(tuple(plants), tuple(dd), tuple(df), tuple(bd), tuple(mm), tuple(mp),
                        lin.observer_spectral_radius(ps), float(np.sum(b) / np.sum(ps.controller.den)),
                        tuple(gm), tuple(pm), tuple(poles), params, T_ctrl_noise_Nm=tuple(noise),
                        dead_zone=DeadZoneCheck(ps, plants)(ps.controller).as_dict(), shaft_noise=tuple(shaft))
