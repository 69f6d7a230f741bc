"""Figures of a run: time series (like the seed's Fig. 6/7), spectrum of the shaft torque
(Fig. 8), root locus of the damping loop (Fig. 5). PNG files, no display needed."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cognitive import design as ds  # noqa: E402
from cognitive import linear as lin  # noqa: E402
from cognitive.pareto import OBJECTIVES  # noqa: E402
from ocm.evaluate.kpi import band_of, spectrum  # noqa: E402

__all__ = ["plot_time_series", "plot_spectrum", "plot_root_locus", "plot_identification", "plot_life_parameters",
           "plot_life_kpis", "plot_life_damage", "plot_fleet", "plot_replay"]


def plot_time_series(off: dict, on: dict, path: Path, title: str = "") -> Path:
    """Speeds and torques over time, without (top) and with (bottom) control."""
    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
    for row, (name, s) in enumerate((("without control", off), ("with control", on))):
        t = s["t_s"]
        ax = axes[row, 0]
        ax.plot(t, s["w1_rad_s"], lw=0.8, label="w1 (motor)")
        ax.plot(t, s["w2_rad_s"], lw=0.8, label="w2 (wheel side)")
        ax.plot(t, s["w2_meas_rad_s"], lw=0.6, alpha=0.7, label="w2 over CAN")
        ax.set_ylabel("speed [rad/s]")
        ax.set_title(f"speeds, {name}")
        ax.legend(loc="upper left", fontsize=8)
        ax = axes[row, 1]
        ax.plot(t, s["T_driver_Nm"], lw=0.8, label="T_driver")
        ax.plot(t, s["T_mot_Nm"], lw=0.8, label="T_mot")
        ax.plot(t, s["T_gear_Nm"], lw=0.8, label="T_gear")
        ax.plot(t, s["T_load_Nm"], lw=0.6, alpha=0.7, label="T_load")
        if np.any(s["T_ctrl_Nm"] != 0.0):
            ax.plot(t, s["T_ctrl_Nm"], lw=0.8, label="T_ctrl")
        ax.set_ylabel("torque [Nm]")
        ax.set_title(f"torques, {name}")
        ax.legend(loc="upper left", fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_spectrum(off: dict, on: dict, ts: float, f0_hz: float, path: Path) -> Path:
    """Amplitude spectrum of T_gear without and with control, the band around the first mode."""
    f, P_off = spectrum(off["T_gear_Nm"], ts)
    _, P_on = spectrum(on["T_gear_Nm"], ts)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    sel = (f > 0.3) & (f <= 60.0)
    ax.semilogy(f[sel], np.sqrt(P_off[sel]), label="without control")
    ax.semilogy(f[sel], np.sqrt(P_on[sel]), label="with control")
    lo, hi = band_of(f0_hz)
    ax.axvspan(lo, hi, color="0.9", zorder=0, label="band around the first mode")
    ax.set_xlabel("f [Hz]")
    ax.set_ylabel("T_gear amplitude density [Nm/sqrt(Hz)]")
    ax.set_title("spectrum of the shaft torque")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_root_locus(plant_linear, ps, path: Path, gains=None) -> Path:
    """Closed-loop poles of the linearised loop as the gain of G_c goes from 0 to 1.5, in the
    s-plane (s = ln(z)/ts) like the seed's Fig. 5; crosses: open loop, dots: the design."""
    gains = np.linspace(0.0, 1.5, 61) if gains is None else gains
    ts = plant_linear.ts
    fig, ax = plt.subplots(figsize=(7, 6))
    for g in gains:
        z = lin.closed_loop_poles(lin.loop_model(plant_linear, ps, g))
        z = z[np.abs(z) > 1e-9]
        s = np.log(z.astype(complex)) / ts / (2 * np.pi)
        ax.plot(s.real, s.imag, ".", ms=2, color=plt.cm.viridis(g / gains[-1]))
    for g, m, lab in ((0.0, "x", "open loop"), (1.0, "o", "design")):
        z = lin.closed_loop_poles(lin.loop_model(plant_linear, ps, g))
        z = z[np.abs(z) > 1e-9]
        s = np.log(z.astype(complex)) / ts / (2 * np.pi)
        ax.plot(s.real, s.imag, m, ms=7, mfc="none" if m == "o" else None, color="k", label=lab)
    for zeta in (0.1, 0.3, 0.5, 0.7):
        r = np.linspace(0, 60, 2)
        ax.plot(-r * zeta, r * np.sqrt(1 - zeta**2), ":", color="0.6", lw=0.8)
        ax.text(-60 * zeta, 60 * np.sqrt(1 - zeta**2), f"zeta {zeta}", fontsize=7, color="0.4")
    ax.set_xlim(-80, 10)
    ax.set_ylim(-5, 70)
    ax.set_xlabel("Re s / 2pi [Hz]")
    ax.set_ylabel("Im s / 2pi [Hz]")
    ax.set_title("root locus of the damping loop (gain of G_c 0 .. 1.5)")
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_identification(result, ts: float, path: Path, window_s: float = 2.0) -> Path:
    """Measured against identified model, like the seed's Fig. 3: w1 and the CAN w2 over a
    window of the record, with the prediction over the horizon (each segment from its own
    state, solid) and the free run over the whole record (dashed)."""
    p = result.prediction
    tick, k0 = p["tick"], int(p["free_first_tick"][0])
    # the window with the most movement of w1 - w2 (the oscillation), from the segment data
    n_seg = tick.shape[0]
    per = max(1, int(round(window_s / ts / tick.shape[1])))
    score = [np.std(p["w1_meas"][i : i + per] - np.nan_to_num(p["w2_meas"][i : i + per])) for i in range(max(1, n_seg - per))]
    first = int(np.argmax(score)) if score else 0
    segs = range(first, min(n_seg, first + per))
    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    for ax, out, free, name in ((axes[0], "w1", "free_w1", "w1 (motor)"), (axes[1], "w2", "free_w2", "w2 over CAN")):
        for j, s in enumerate(segs):
            t = tick[s] * ts
            ax.plot(t, p[f"{out}_meas"][s], ".", ms=1.5, color="0.35", label="measured" if j == 0 else None)
            ax.plot(t, p[out][s], lw=1.0, color="C0", label=f"model, {result.horizon_s:g} s horizon" if j == 0 else None)
        lo, hi = tick[segs[0], 0], tick[segs[-1], -1] + 1
        tt = np.arange(max(lo, k0), hi)
        ax.plot(tt * ts, p[free][tt], "--", lw=0.8, color="C1", label="model, free run")
        fit = result.fit_percent[f"{out}_rad_s"]
        ffit = result.free_run_fit_percent[f"{out}_rad_s"]
        ax.set_title(f"{name}: fit {fit:.1f} % over the horizon, {ffit:.1f} % free run")
        ax.set_ylabel("speed [rad/s]")
        ax.legend(loc="upper left", fontsize=8)
    axes[1].set_xlabel("t [s]")
    est = ", ".join(f"{k} = {v:.4g} +- {result.std_errors[k]:.2g}" for k, v in result.params.items())
    fig.suptitle(f"identification: {est}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_replay(cols: dict, ticks: dict, periods: dict, path: Path, title: str = "", max_points: int = 200_000) -> Path:
    """A replay (``ocm replay``): the recorded speeds, T_mot with the observer's T_gear_hat,
    the T_ctrl the set would have commanded, and the monitor's oscillation and model-error
    gains with its fault and drift periods shaded."""
    t = ticks["t_s"]
    d = max(1, t.size // max_points)
    fig, axes = plt.subplots(4, 1, figsize=(12, 10), sharex=True)
    ax = axes[0]
    ax.plot(t[::d], cols["w1_rad_s"][::d], lw=0.7, label="w1 (motor)")
    w2 = np.where(np.asarray(cols.get("w2_valid", np.ones(t.size))) > 0.5, cols["w2_rad_s"], np.nan)
    ax.plot(t[::d], w2[::d], lw=0.7, label="w2 over CAN")
    ax.set_ylabel("speed [rad/s]")
    ax.legend(loc="upper left", fontsize=8)
    ax = axes[1]
    ax.plot(t[::d], cols["T_mot_Nm"][::d], lw=0.7, label="T_mot (recorded)")
    ax.plot(t[::d], ticks["T_gear_hat_Nm"][::d], lw=0.7, label="T_gear_hat (observer)")
    ax.set_ylabel("torque [Nm]")
    ax.legend(loc="upper left", fontsize=8)
    ax = axes[2]
    ax.plot(t[::d], ticks["T_ctrl_Nm"][::d], lw=0.7, color="C3", label="T_ctrl it would have commanded")
    ax.set_ylabel("T_ctrl [Nm]")
    ax.legend(loc="upper left", fontsize=8)
    ax = axes[3]
    tp = periods["t_s"]
    ax.plot(tp, periods["oscillation_gain"], lw=0.8, label="oscillation gain")
    ax.plot(tp, periods["model_error_gain"], lw=0.8, label="model-error gain (drift)")
    for mask, color, name in ((np.array([bool(f) for f in periods["faults"]]), "C3", "fault"),
                              (periods["drifted"] > 0.5, "C1", "drifted")):  # fmt: skip
        if mask.any():
            ax.fill_between(tp, 0, 1, where=mask, transform=ax.get_xaxis_transform(), color=color, alpha=0.2,
                            label=name)  # fmt: skip
    ax.set_ylabel("monitor")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper left", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_bode(plants: dict, ps, path: Path) -> Path:
    """The loop transfer L = G_c H of ``ps`` (positive feedback, the critical point is L = 1)
    on each plant of ``plants`` (name -> cognitive.design.NominalPlant): magnitude and phase,
    and |1 - L| against the modulus margin; the margins of the nominal plant in the title."""
    ts = ps.sample_time_s
    w = lin.margin_grid(ts)
    f = w / (2 * np.pi * ts)
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    title = ""
    for j, (name, p) in enumerate(plants.items()):
        L = lin.open_loop_transfer(lin.open_loop(p.linear(ts), ps), ps, w)
        mm, gm, pm = ds.loop_margins(L)
        if j == 0:
            title = f"{name}: modulus margin {mm:.3f}, gain margin {20 * np.log10(gm):.1f} dB, phase margin {pm:.0f} deg"
        kw = dict(lw=1.2 if j == 0 else 0.7, alpha=1.0 if j == 0 else 0.6, label=name)
        axes[0].semilogx(f, 20 * np.log10(np.maximum(np.abs(L), 1e-12)), **kw)
        axes[1].semilogx(f, np.degrees(np.angle(L)), **kw)
        axes[2].semilogx(f, np.abs(1 - L), **kw)
    axes[0].axhline(0.0, color="0.5", lw=0.6)
    axes[0].set_ylabel("|L| [dB]")
    axes[1].set_ylabel("arg L [deg]")
    axes[1].axhline(0.0, color="0.5", lw=0.6)
    axes[2].axhline(0.5, color="r", lw=0.8, ls=":", label="modulus margin 0.5")
    axes[2].set_ylabel("|1 - L|")
    axes[2].set_xlabel("f [Hz]")
    axes[2].set_ylim(0, 2.5)
    axes[0].legend(fontsize=7, ncol=3)
    axes[2].legend(fontsize=7)
    axes[0].set_title(f"loop transfer G_c H (positive feedback)\n{title}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


_MODES = ("OFF", "FALLBACK", "NOMINAL", "DEGRADED", "CANDIDATE_VALIDATION", "SHADOW", "CROSSFADE")


def plot_supervision(sig: dict, transitions, ts: float, path: Path, fixed: dict | None = None, title: str = "") -> Path:
    """The supervisor's mode over time above the shaft torque and T_ctrl (with the fixed first
    design beside the adaptive run, if given)."""
    t = sig["t_s"]
    fig, axes = plt.subplots(3, 1, figsize=(12, 7.5), sharex=True, gridspec_kw={"height_ratios": [1, 2, 1.3]})
    tt, mm = [0.0], ["NOMINAL" if not transitions else transitions[0].src]
    for tr in transitions:
        tt.append(tr.tick * ts)
        mm.append(tr.dst)
    tt.append(t[-1] if t.size else 0.0)
    mm.append(mm[-1])
    axes[0].step(tt, [_MODES.index(m) for m in mm], where="post", color="k", lw=1.0)
    axes[0].set_yticks(range(len(_MODES)), _MODES, fontsize=7)
    axes[0].set_title(title or "supervisor mode", fontsize=10)
    if fixed is not None:
        axes[1].plot(t, fixed["T_gear_Nm"], lw=0.6, color="C1", alpha=0.8, label="T_gear, fixed first design")
        axes[2].plot(t, fixed["T_ctrl_Nm"], lw=0.6, color="C1", alpha=0.8, label="fixed")
    axes[1].plot(t, sig["T_gear_Nm"], lw=0.6, color="C0", label="T_gear, OCM")
    axes[1].plot(t, sig["T_driver_Nm"], lw=0.8, color="0.4", label="T_driver")
    axes[1].set_ylabel("torque [Nm]")
    axes[1].legend(loc="upper right", fontsize=8)
    axes[2].plot(t, sig["T_ctrl_Nm"], lw=0.6, color="C0", label="OCM")
    axes[2].set_ylabel("T_ctrl [Nm]")
    axes[2].set_xlabel("t [s]")
    axes[2].legend(loc="upper right", fontsize=8)
    for tr in transitions:
        if tr.reason.startswith(("switched", "rollback", "fault")):
            for ax in axes[1:]:
                ax.axvline(tr.tick * ts, color="r" if tr.dst == "FALLBACK" else "g", lw=0.6, ls="--")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_pareto(pareto, path: Path, used=None) -> Path:
    """The designs of a Pareto set in the comfort / robustness plane (colour: effort, size:
    stress), the non-dominated ones ringed, the target vector's choice starred; ``used``: the
    objectives of the design actually used, if it is another one (a black diamond)."""
    F = np.asarray(pareto.F, dtype=float)
    ic, ir, ie, isr = (OBJECTIVES.index(n) for n in ("comfort", "robustness", "effort", "stress"))
    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    ok = np.all(np.isfinite(F), axis=1)
    st = F[ok, isr]
    size = 30 + 120 * (st - st.min()) / (np.ptp(st) or 1.0) if st.size else 30
    sc = ax.scatter(F[ok, ic], F[ok, ir], c=F[ok, ie], s=size, cmap="viridis", zorder=2)
    fig.colorbar(sc, ax=ax, label="effort")
    fr = np.asarray(pareto.front, dtype=int)
    ax.scatter(F[fr, ic], F[fr, ir], s=260, facecolors="none", edgecolors="k", lw=1.0, label="Pareto front", zorder=3)
    ax.scatter(F[pareto.chosen, ic], F[pareto.chosen, ir], marker="*", s=350, color="r", zorder=4,
               label="chosen by the target vector")  # fmt: skip
    if used is not None:
        ax.scatter([used[ic]], [used[ir]], marker="D", s=90, color="k", zorder=5, label="design used")
    for j, st_ in enumerate(pareto.settings):
        if ok[j]:
            ax.annotate(f"mm {st_['min_modulus_margin']:g}, zeta {st_['zeta_ref']:g}", (F[j, ic], F[j, ir]), fontsize=7,
                        xytext=(5, 5), textcoords="offset points")  # fmt: skip
    w = dict(zip(OBJECTIVES, pareto.target.as_array()))
    ax.set_xlabel("comfort (residual oscillation after a tip-in, lower is better)")
    ax.set_ylabel("robustness (1 - smallest modulus margin)")
    ax.set_title("designs and their objectives; target " + ", ".join(f"{k} {v:.2f}" for k, v in w.items()), fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


_MODE_STYLE = {"off": dict(color="0.5", ls=":"), "fixed": dict(color="tab:orange"), "adaptive": dict(color="tab:blue"),
               "oracle": dict(color="k", ls="--")}  # fmt: skip


def _by_mode(ep: dict, mode: str, col: str):
    sel = ep["mode"] == mode
    return ep["age_years"][sel], ep[col][sel]


def _save_life_grid(fig, axes, title: str, path: Path) -> Path:
    """A grid of panels over the age: grids, legends, the age axis below, the title; saved."""
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("age [years]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_life_parameters(ep: dict, modes, path: Path) -> Path:
    """The drive train over the life, true against what each mode's OCM believes (identified,
    or the start-of-life design model when fixed): stiffness, backlash, first mode, ambient."""
    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
    first = ep["mode"] == modes[0]
    age = ep["age_years"][first]
    for ax, (true, ident, label) in zip(axes.flat, (
            ("true_stiffness_Nm_per_rad", "identified_stiffness_Nm_per_rad", "stiffness [Nm/rad]"),
            ("true_backlash_half_width_rad", "identified_backlash_half_width_rad", "backlash half width [rad]"),
            ("true_f0_hz", None, "first mode [Hz]"), ("ambient_C", None, "ambient temperature [C]"))):  # fmt: skip
        ax.plot(age, ep[true][first], color="k", lw=1.2, label="true")
        if ident is not None:
            for m in modes:
                if m not in ("off", "oracle"):  # the oracle believes the truth
                    a, v = _by_mode(ep, m, ident)
                    ax.plot(a, v, lw=1.0, drawstyle="steps-post", label=f"believed ({m})", **_MODE_STYLE[m])
        ax.set_ylabel(label)
    return _save_life_grid(fig, axes, "drive train over the life: true and identified", path)


def plot_life_kpis(ep: dict, modes, path: Path) -> Path:
    """KPIs over the life per mode: peak reduction in the epoch's drive, the clean tip-in
    probe's damping ratio and settling time, the residual oscillation, the effort, and each
    mode's loss of damping ratio against the oracle (when the life has one)."""
    fig, axes = plt.subplots(3, 2, figsize=(12, 10), sharex=True)
    for ax, (col, label) in zip(axes.flat, (("peak_reduction_db", "peak reduction in the drive [dB]"),
                                            ("probe_damping_ratio", "damping ratio (clean tip-in probe)"),
                                            ("probe_settling_s", "settling after a clean tip-in [s]"),
                                            ("residual_oscillation_Nm", "residual oscillation of T_gear [Nm RMS]"),
                                            ("effort_rms_Nm", "effort: T_ctrl [Nm RMS]"),
                                            ("loss_damping_ratio", "loss of damping ratio against the oracle"))):  # fmt: skip
        for m in modes:
            a, v = _by_mode(ep, m, col)
            if np.isfinite(v).any():
                ax.plot(a, v, lw=1.0, label=m, **_MODE_STYLE[m])
        ax.set_ylabel(label)
    return _save_life_grid(fig, axes, "damping over the life", path)


def plot_life_damage(ep: dict, modes, path: Path) -> Path:
    """Accumulated fatigue damage of the shaft (Miner's sum of the rainflow cycles) per mode."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for m in modes:
        a, v = _by_mode(ep, m, "damage_total")
        ax.plot(a, v, lw=1.2, label=m, **_MODE_STYLE[m])
    ax.set_yscale("log")
    ax.set_xlabel("age [years]")
    ax.set_ylabel("damage (Miner's sum)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    ax.set_title("shaft fatigue damage over the life")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_fleet(lives: dict[str, dict], path: Path) -> Path:
    """A fleet over the life: per mode the median and the 10-90 % band over vehicles of the
    peak reduction and of the accumulated damage; beside it the spread over the vehicles of the
    end-of-life damping ratio (the clean tip-in probe's) per mode."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    modes = [m for m in ("off", "fixed", "adaptive", "oracle") if any(m in set(ep["mode"]) for ep in lives.values())]
    for m in modes:
        for ax, col in ((axes[0], "peak_reduction_db"), (axes[1], "damage_total")):
            series = [_by_mode(ep, m, col) for ep in lives.values()]
            n = min(s[0].size for s in series)
            if n == 0:
                continue
            V = np.array([s[1][:n] for s in series])
            if not np.isfinite(V).any():
                continue
            age = series[0][0][:n]
            ax.plot(age, np.nanmedian(V, axis=0), label=m, **_MODE_STYLE[m])
            ax.fill_between(age, np.nanpercentile(V, 10, axis=0), np.nanpercentile(V, 90, axis=0), alpha=0.2,
                            color=_MODE_STYLE[m]["color"])  # fmt: skip
    axes[0].set_ylabel("peak reduction [dB]")
    axes[1].set_ylabel("damage (Miner's sum)")
    axes[1].set_yscale("log")
    for ax in axes[:2]:
        ax.set_xlabel("age [years]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    # the end of life per mode: the damping ratio of the clean tip-in probe (what the regret is measured in)
    ends = {m: [float(_by_mode(ep, m, "probe_damping_ratio")[1][-1]) for ep in lives.values()] for m in modes}
    if ends:
        axes[2].boxplot(list(ends.values()), tick_labels=list(ends))
    axes[2].set_ylabel("damping ratio at end of life (clean tip-in probe)")
    axes[2].grid(alpha=0.3)
    fig.suptitle(f"fleet of {len(lives)} runs: median and 10-90 % over vehicles")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
