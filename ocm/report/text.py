"""Plain-text tables for the terminal: an experiment's KPIs per scenario, a life's per mode."""

from __future__ import annotations

__all__ = ["summary_table", "life_table"]


def _num(d: dict | None, key: str, fmt: str = "{:.1f}") -> str:
    v = (d or {}).get(key)
    return fmt.format(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"


def summary_table(summary: dict) -> str:
    """The KPIs per scenario as a plain-text table (printed at the end of ``ocm run``): the
    spectral peak reductions and the largest T_ctrl over the drive; the damping ratio and the
    settling after a clean tip-in of the set active at the end, on the drive train as it is then."""
    rows = [("scenario", "peak red. [dB]", "at f0 [dB]", "max|T_ctrl| [Nm]", "zeta (end)", "tip-in settling [s]",
             "switches", "fallbacks", "final set")]  # fmt: skip
    unsettled = []  # (row, residual with control, without): tip-ins whose oscillation never stayed below 5 %

    def settling(label: str, t: dict | None) -> str:
        if (t or {}).get("tip_in_settled") is False:
            unsettled.append((label, t["tip_in_residual_Nm"], t["tip_in_residual_uncontrolled_Nm"]))
            return _num(t, "tip_in_settling_time_s", "{:.3f}") + "*"
        return _num(t, "tip_in_settling_time_s", "{:.3f}")

    for name, e in summary["scenarios"].items():
        sv = e["supervision"]
        rows.append((name, _num(e["kpis"], "peak_reduction_db"), _num(e["kpis"], "peak_reduction_at_f0_db"),
                     _num(e["kpis"], "max_abs_T_ctrl_Nm"), _num(e.get("final_truth"), "closed_loop_damping_ratio", "{:.3f}"),
                     settling(name, e.get("final_truth")), str(sv["switches"]), str(sv["fallbacks"]), sv["final_set"]))  # fmt: skip
        if "kpis_fixed" in e:
            k, t = e["kpis_fixed"], e.get("final_truth_fixed")
            rows.append((f"{name} (fixed)", _num(k, "peak_reduction_db"), _num(k, "peak_reduction_at_f0_db"),
                         _num(k, "max_abs_T_ctrl_Nm"), _num(t, "closed_loop_damping_ratio", "{:.3f}"),
                         settling(f"{name} (fixed)", t), "", "", (t or {}).get("parameter_set", "")))  # fmt: skip
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows]
    src = next((e["final_truth"]["sources"] for e in summary["scenarios"].values()
                if "sources" in (e.get("final_truth") or {})), None)  # fmt: skip
    notes = []
    if src is not None:
        notes = ["peak reductions, max|T_ctrl| and tip-in settling: measured on the plant (simulated);",
                 f"zeta (end): from {src['closed_loop_damping_ratio']}"]  # fmt: skip
    if unsettled:
        notes.append("* the tip-in's oscillation does not stay below 5 % of its first peak within the probe; left at its "
                     "end: " + ", ".join(f"{n} {a:.2f} Nm (without control {b:.2f} Nm)" for n, a, b in unsettled))  # fmt: skip
    if summary.get("damping_off"):
        notes.append(f"damping off: {summary['damping_off']}")
    return "\n".join([lines[0], "-" * len(lines[0])] + lines[1:] + notes)


def life_table(summary: dict) -> str:
    """The life's summary per mode, as a table for the terminal: the peak reduction, the damping
    ratio of the clean tip-in probe at the start and the end and its loss against the oracle,
    the residual oscillation, damage, re-identifications and switches; the regret and the drive
    train below."""
    head = (f"{'mode':<10}{'peak red. start':>17}{'end [dB]':>10}{'damping start':>15}{'end':>7}{'loss vs oracle':>16}"
            f"{'residual end [Nm]':>19}{'damage':>10}{'re-ident.':>11}{'switches':>10}")  # fmt: skip
    lines = [head, "-" * len(head)]
    for m, d in summary["modes"].items():

        def f(v, fmt):  # "-" for a KPI the mode has not (no reduction without damping), in the column's width
            return format(v, fmt) if v is not None else "-".rjust(int(fmt.split(".")[0]))
        lines.append(f"{m:<10}{f(d['peak_reduction_start_db'], '17.1f')}{f(d['peak_reduction_end_db'], '10.1f')}"
                     f"{f(d.get('damping_ratio_start'), '15.3f')}{f(d.get('damping_ratio_end'), '7.3f')}"
                     f"{f(d.get('loss_end_damping_ratio'), '16.3f')}{f(d['residual_oscillation_end_Nm'], '19.2f')}"
                     f"{d['damage_total']:10.3g}{d['reidentifications']:11d}{d['switches']:10d}")  # fmt: skip
    r = summary.get("regret")
    if r and r.get("adaptive_of_oracle_damping_ratio") is not None:
        lines.append(f"damping ratio at the end of life, of the oracle's: adaptive {r['adaptive_of_oracle_damping_ratio']:.0%}, "
                     f"fixed {r['fixed_of_oracle_damping_ratio']:.0%}")  # fmt: skip
    dt = summary.get("drive_train", {})
    if dt:
        lines.append("drive train: " + ", ".join(f"{k} {v['start']:.4g} -> {v['end']:.4g}" for k, v in dt.items()))
    if summary.get("damping_off"):
        lines.append(f"damping off: {summary['damping_off']}")
    return "\n".join(lines)
