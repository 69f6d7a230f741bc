"""Export of the real-time layer as a self-contained C99 module (one .c, one .h).

The C code is the same tick as :mod:`controller.rt`, written out operation for operation in the
same order (observer with the optional load estimate, G_c as differencer + DF2T, the envelope,
two parameter slots with an atomic swap or a bumpless cross-fade, the intervention counters),
so that in double precision it gives the same bits as the compiled Python layer; compile it
without floating-point contraction (``-ffp-contract=off``; the default of most compilers for
targets without FMA). ``min``/``max`` are written as numba evaluates them (``max(a, b)`` is
``b > a ? b : a``), which matters only for NaN, which the guards keep out anyway.

No dynamic allocation, no recursion, only ``fabs`` (``fabsf``) from libm. The parameter record's fields
are those of :data:`controller.params.RT_FIELDS`, filled by :func:`controller.params.rt_record`
(one source of truth for the conversion); the exported set is compiled in as
``ocm_rt_params_default``, and any other set can be passed as a struct or loaded from a flat
array of RT_FIELDS values (``ocm_rt_params_load``), e.g. received over a calibration link.
The CAN delay (the ring size) is fixed at export.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

from controller.params import RT_FIELDS, ParameterSet, rt_record
from controller.rt import ring_length

__all__ = ["export_c", "c_compiler", "build_shared", "report", "C_INPUTS", "C_OUTPUTS"]

C_INPUTS = ("w1_rad_s", "w2_meas_rad_s", "w2_valid", "w2_new", "T_mot_Nm", "T_driver_Nm", "w2_age")
C_OUTPUTS = ("T_ref_Nm", "T_ctrl_Nm", "T_gear_hat_Nm")

_HEADER = r"""/* ocm_rt.h: the real-time layer of the OCM damping framework (observer, damping
 * controller G_c with its zero at z = 1, output envelope, two parameter slots), exported
 * from Python by controller.export_c. Parameter set: @ID@.
 * @PROV@
 *
 * Order at each tick (ocm_rt_step), as in controller/rt.py: inputs w1(k), w2_meas(k) (the CAN
 * value, w2 sampled at k - N) with its validity and whether its frame arrived at this tick,
 * T_mot(k), T_driver(k), the frame's age; e1 = w1 - w1_hat(k), e2 = w2_meas - w2_hat(k - N)
 * from the ring, or w2_hat(k - age) at the tick a frame arrives late with a known age (CAN
 * latency jitter; at most OCM_RT_RING, the ring's length, and never less than N) (a
 * set designed for frames, w2_at_arrival != 0, takes e2 only at the ticks a frame arrives
 * and 0 in between); T_gear_hat(k) = C*b(dphi_hat(k)); G_c on its
 * difference; observer update to k + 1; envelope (fade, speed fade, saturation, rate limit).
 * A non-finite w1 or T_mot holds the observer and fades the damping out; a non-finite or
 * invalid w2 switches the w2 correction off; a non-finite internal value restarts observer and
 * controller from the measurement. Every intervention is counted.
 *
 * C99, no dynamic allocation, libm's fabs only. Real type: @REAL@.
 */
#ifndef OCM_RT_H
#define OCM_RT_H

#include <stdint.h>

typedef @REAL@ ocm_real;

#define OCM_RT_DELAY @N@            /* CAN delay of w2 in ticks, fixed at export */
#define OCM_RT_RING @NRING@          /* ring size: max(delay, 1), the delay plus the latency jitter exported for */
#define OCM_RT_NFIELDS @NFIELDS@     /* fields of a parameter record */

/* One parameter set, the fields of controller.params.RT_FIELDS in that order. */
typedef struct {
@FIELDS@
} ocm_rt_params;

/* The state of one slot: observer, controller, envelope, counters, the ring of w2_hat. */
typedef struct {
    ocm_real w1h, w2h, dphih, tlh, u_prev, z1, z2, z3, T_out, g;
    uint32_t n_saturated, n_rate_limited, n_faded, n_bad_input, n_bad_state;
    ocm_real ring[OCM_RT_RING];
} ocm_rt_slot;

/* The layer: two slots with their parameter sets, the cross-fade, the ring position. */
typedef struct {
    ocm_rt_params p[2];
    ocm_rt_slot s[2];
    int active;           /* slot that acts: 0 or 1 */
    ocm_real lam;         /* cross-fade position 0..1 */
    ocm_real lam_step;    /* > 0 while a cross-fade runs */
    ocm_real T_last;      /* the output given last tick */
    uint32_t n_swaps;     /* completed cross-fades */
    uint32_t pos;         /* ring position, k mod OCM_RT_RING */
} ocm_rt;

/* The exported parameter set, compiled in. */
extern const ocm_rt_params ocm_rt_params_default;

/* Both slots get *p (NULL: the compiled-in set); observer, controller and envelope at 0 (the
 * damping faded out), slot 0 active. */
void ocm_rt_init(ocm_rt *rt, const ocm_rt_params *p);

/* One tick. in: w1 [rad/s], w2_meas [rad/s], w2_valid (0 or 1), w2_new (1 at the tick its
 * frame arrived, else 0), T_mot [Nm], T_driver [Nm], w2_age (the frame's age in ticks: now
 * minus the tick the wheel speed was sampled at, where the bus tells it, e.g. by a time stamp
 * or the sender's schedule; 0 or NaN: not known, the CAN delay is assumed).
 * out: T_ref = T_driver + T_ctrl, T_ctrl, T_gear_hat [Nm]. in is never modified. */
void ocm_rt_step(ocm_rt *rt, const ocm_real in[7], ocm_real out[3]);

/* Switch to *p at this tick boundary: atomically (crossfade_s <= 0: the active slot's
 * parameters are replaced, observer and controller carry on) or bumplessly (the other slot
 * starts from the active slot's state with *p and its output fades in over crossfade_s).
 * Returns 0, or -1 (nothing changed) while a cross-fade is still running. */
int ocm_rt_swap(ocm_rt *rt, const ocm_rt_params *p, ocm_real crossfade_s);

/* Fill *p from a flat array of OCM_RT_NFIELDS doubles (RT_FIELDS order). */
void ocm_rt_params_load(ocm_rt_params *p, const double rec[OCM_RT_NFIELDS]);

/* Intervention counts summed over both slots, then the swaps: n_saturated, n_rate_limited,
 * n_faded, n_bad_input, n_bad_state, n_swaps. */
void ocm_rt_counters(const ocm_rt *rt, uint32_t out[6]);

/* Size of ocm_rt in bytes (for callers that hold it as an opaque buffer). */
uint32_t ocm_rt_sizeof(void);

#endif
"""

_SOURCE = r"""/* ocm_rt.c: see ocm_rt.h. Exported by controller.export_c from controller/rt.py. */
#include "ocm_rt.h"

#include <math.h>
#include <string.h>

#define R(x) ((ocm_real)(x))
#define OCM_FABS @FABS@
/* as numba evaluates Python's max(a, b) and min(a, b) */
#define OCM_MAX(a, b) ((b) > (a) ? (b) : (a))
#define OCM_MIN(a, b) ((b) < (a) ? (b) : (a))

const ocm_rt_params ocm_rt_params_default = {
@VALUES@
};

static int finite_(ocm_real x) { return x - x == R(0.0); } /* 0 for NaN and +-inf */

void ocm_rt_params_load(ocm_rt_params *p, const double rec[OCM_RT_NFIELDS]) {
@LOAD@
}

void ocm_rt_init(ocm_rt *rt, const ocm_rt_params *p) {
    memset(rt, 0, sizeof *rt);
    if (p == 0) p = &ocm_rt_params_default;
    rt->p[0] = *p;
    rt->p[1] = *p;
}

uint32_t ocm_rt_sizeof(void) { return (uint32_t)sizeof(ocm_rt); }

/* One tick of one slot; returns its T_ctrl, and T_gear_hat through *u_out. */
static ocm_real slot_step(const ocm_rt_params *P, ocm_rt_slot *S, uint32_t pos, ocm_real w1, ocm_real w2m,
                          ocm_real w2v, ocm_real w2new, ocm_real w2age, ocm_real Tmot, ocm_real *u_out) {
    const int bad_in = !(finite_(w1) && finite_(Tmot));
    const int w2ok = w2v != R(0.0) && finite_(w2m) && !bad_in;
    const int w2fresh = w2ok && (w2new != R(0.0) || P->w2_at_arrival == R(0.0));
    const ocm_real w1h = S->w1h, w2h = S->w2h, dph = S->dphih, tlh = S->tlh;
    ocm_real w2h_del, e1, e2, u, d, y, z1, z2, z3, w1n, w2n, dphn, tln, g, sp, T, last, dmax, tmax;
    int enabled;
#if OCM_RT_DELAY > 0
    {   /* w2_hat of the comparison's age: the delay, or a frame's known age at its arrival */
        uint32_t a = (uint32_t)OCM_RT_DELAY, j;
        if (w2new != R(0.0) && w2age > (ocm_real)OCM_RT_DELAY) /* a late frame (false for NaN) */
            a = w2age >= (ocm_real)OCM_RT_RING ? (uint32_t)OCM_RT_RING : (uint32_t)w2age;
        j = pos + (uint32_t)OCM_RT_RING - a;
        if (j >= (uint32_t)OCM_RT_RING) j -= (uint32_t)OCM_RT_RING;
        w2h_del = S->ring[j];
    }
    S->ring[pos] = w2h;
#else
    (void)pos;
    (void)w2age;
    w2h_del = w2h;
#endif
    e1 = bad_in ? R(0.0) : w1 - w1h;
    e2 = w2fresh ? w2m - w2h_del : R(0.0);
    e2 = e2 - P->w2_db_depth * OCM_MIN(OCM_MAX(e2, -P->w2_db), P->w2_db); /* the quantum's deadband */
    u = P->C * (dph - OCM_MIN(OCM_MAX(dph, -P->phiB), P->phiB));
    /* G_c: difference, then DF2T */
    d = u - S->u_prev;
    y = P->n0 * d + S->z1;
    z1 = P->n1 * d - P->a1 * y + S->z2;
    z2 = P->n2 * d - P->a2 * y + S->z3;
    z3 = -P->a3 * y;
    if (bad_in) {
        w1n = w1h; w2n = w2h; dphn = dph; tln = tlh; /* no prediction without T_mot: hold */
    } else {
        w1n = w1h + P->ts_J1 * (Tmot - u) + P->L11 * e1 + P->L12 * e2;
        w2n = w2h + P->ts_J2 * (u - tlh) + P->L21 * e1 + P->L22 * e2;
        dphn = dph + P->half_ts * (w1n - w2n + w1h - w2h) + P->L31 * e1 + P->L32 * e2;
        tln = tlh + P->L41 * e1 + P->L42 * e2;
    }
    if (!(finite_(w1n) && finite_(w2n) && finite_(dphn) && finite_(tln) && finite_(y) && finite_(z1) &&
          finite_(z2) && finite_(z3))) {
        /* restart from the measurement, never carry a non-finite value */
        w1n = finite_(w1) ? w1 : R(0.0);
        w2n = w2ok ? w2m : w1n;
        dphn = R(0.0);
        tln = R(0.0);
        u = R(0.0);
        y = z1 = z2 = z3 = R(0.0);
        S->n_bad_state += 1u;
    }
    S->w1h = w1n; S->w2h = w2n; S->dphih = dphn; S->tlh = tln;
    S->u_prev = u; S->z1 = z1; S->z2 = z2; S->z3 = z3;
    /* envelope */
    enabled = !bad_in && (w2ok || P->require_w2 == R(0.0));
    g = S->g;
    g = enabled ? OCM_MIN(g + P->fade_step, R(1.0)) : OCM_MAX(g - P->fade_step, R(0.0));
    S->g = g;
    sp = R(1.0);
    if (P->w_band_inv != R(0.0))
        sp = finite_(w1) ? OCM_MIN(OCM_MAX((OCM_FABS(w1) - P->w_lo) * P->w_band_inv, R(0.0)), R(1.0)) : R(0.0);
    T = g * sp * y;
    if (g * sp < R(1.0)) S->n_faded += 1u;
    if (bad_in) S->n_bad_input += 1u;
    tmax = P->T_max;
    if (T > tmax || T < -tmax) {
        T = T > R(0.0) ? tmax : -tmax;
        S->n_saturated += 1u;
    }
    last = S->T_out;
    dmax = P->dT_max;
    if (T - last > dmax) {
        T = last + dmax;
        S->n_rate_limited += 1u;
    } else if (last - T > dmax) {
        T = last - dmax;
        S->n_rate_limited += 1u;
    }
    S->T_out = T;
    *u_out = u;
    return T;
}

void ocm_rt_step(ocm_rt *rt, const ocm_real in[7], ocm_real out[3]) {
    const ocm_real w1 = in[0], w2m = in[1], w2v = in[2], w2new = in[3], Tmot = in[4], Tdrv = in[5], w2age = in[6];
    const int a = rt->active, o = 1 - a;
    ocm_real u, uo, T, To, lam, last, dmax;
    T = slot_step(&rt->p[a], &rt->s[a], rt->pos, w1, w2m, w2v, w2new, w2age, Tmot, &u);
    if (rt->lam_step > R(0.0)) {
        To = slot_step(&rt->p[o], &rt->s[o], rt->pos, w1, w2m, w2v, w2new, w2age, Tmot, &uo);
        lam = OCM_MIN(rt->lam + rt->lam_step, R(1.0));
        T = (R(1.0) - lam) * T + lam * To;
        u = (R(1.0) - lam) * u + lam * uo;
        /* the blend of two rate-limited outputs can still move faster: limit it once more
         * against the output actually given last tick, with the tighter limit */
        last = rt->T_last;
        dmax = OCM_MIN(rt->p[a].dT_max, rt->p[o].dT_max);
        if (T - last > dmax || last - T > dmax) {
            T = T > last ? last + dmax : last - dmax;
            rt->s[a].n_rate_limited += 1u;
        }
        if (lam >= R(1.0)) {
            rt->active = o;
            rt->lam = R(0.0);
            rt->lam_step = R(0.0);
            rt->n_swaps += 1u;
            rt->s[o].T_out = T; /* the new active set continues from what was given */
        } else {
            rt->lam = lam;
        }
    }
    rt->T_last = T;
    rt->pos = rt->pos + 1u == (uint32_t)OCM_RT_RING ? 0u : rt->pos + 1u;
    out[0] = Tdrv + T;
    out[1] = T;
    out[2] = u;
}

int ocm_rt_swap(ocm_rt *rt, const ocm_rt_params *p, ocm_real crossfade_s) {
    const int a = rt->active, o = 1 - a;
    ocm_real ts;
    if (crossfade_s <= R(0.0)) {
        rt->p[a] = *p;
        return 0;
    }
    if (rt->lam_step > R(0.0)) return -1;
    rt->p[o] = *p;
    /* the dynamic state only; each slot keeps its own counters */
    rt->s[o].w1h = rt->s[a].w1h; rt->s[o].w2h = rt->s[a].w2h; rt->s[o].dphih = rt->s[a].dphih;
    rt->s[o].tlh = rt->s[a].tlh; rt->s[o].u_prev = rt->s[a].u_prev; rt->s[o].z1 = rt->s[a].z1;
    rt->s[o].z2 = rt->s[a].z2; rt->s[o].z3 = rt->s[a].z3; rt->s[o].T_out = rt->s[a].T_out;
    rt->s[o].g = rt->s[a].g;
    memcpy(rt->s[o].ring, rt->s[a].ring, sizeof rt->s[a].ring);
    rt->lam = R(0.0);
    ts = R(2.0) * p->half_ts;
    rt->lam_step = OCM_MIN(R(1.0), ts / crossfade_s);
    return 0;
}

void ocm_rt_counters(const ocm_rt *rt, uint32_t out[6]) {
    out[0] = rt->s[0].n_saturated + rt->s[1].n_saturated;
    out[1] = rt->s[0].n_rate_limited + rt->s[1].n_rate_limited;
    out[2] = rt->s[0].n_faded + rt->s[1].n_faded;
    out[3] = rt->s[0].n_bad_input + rt->s[1].n_bad_input;
    out[4] = rt->s[0].n_bad_state + rt->s[1].n_bad_state;
    out[5] = rt->n_swaps;
}
"""

_BENCH = r"""#define _POSIX_C_SOURCE 199309L
#include "ocm_rt.h"
#include <stdio.h>
#include <time.h>
/* time per tick of ocm_rt_step on a drive-like input (a moving motor torque, w2 valid) */
int main(void) {
    static ocm_rt rt;
    ocm_real in[7] = {R0(100.0), R0(100.0), R0(1.0), R0(1.0), R0(20.0), R0(30.0), R0(0.0)}, out[3];
    volatile ocm_real sink = 0;
    struct timespec t0, t1;
    const long n = 20000000L;
    long k;
    double best = 1e30;
    int rep;
    ocm_rt_init(&rt, 0);
    for (rep = 0; rep < 3; ++rep) {
        clock_gettime(CLOCK_MONOTONIC, &t0);
        for (k = 0; k < n; ++k) {
            in[4] = R0(20.0) + (ocm_real)(k & 255) * R0(0.1);
            in[0] = R0(100.0) + (ocm_real)(k & 63) * R0(0.01);
            ocm_rt_step(&rt, in, out);
            sink += out[1];
        }
        clock_gettime(CLOCK_MONOTONIC, &t1);
        {
            double s = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
            if (s < best) best = s;
        }
    }
    printf("%.6f\n", best / (double)n * 1e9);
    return sink == 12345.0;
}
"""


def _literal(v: float, real: str) -> str:
    if math.isinf(v):
        return "INFINITY" if v > 0 else "-INFINITY"
    s = repr(float(v))
    if "e" not in s and "." not in s and "inf" not in s:
        s += ".0"
    return s + ("f" if real == "float" else "")


def export_c(ps: ParameterSet, out: Path, real: str = "double", w2_jitter_samples: int = 0) -> tuple[Path, Path]:
    """Write ``ocm_rt.h`` and ``ocm_rt.c`` for ``ps`` (compiled in as the default set) into
    ``out``; ``real`` is ``"double"`` or ``"float"``; ``w2_jitter_samples``: how many ticks
    after the CAN delay a frame may arrive (the ring then keeps that many more past estimates
    for the input w2_age). Returns the paths (.h, .c)."""
    if real not in ("double", "float"):
        raise ValueError(f"real must be 'double' or 'float', got {real!r}")
    if isinstance(w2_jitter_samples, bool) or not isinstance(w2_jitter_samples, int) or w2_jitter_samples < 0:
        raise ValueError(f"w2_jitter_samples must be an integer >= 0, got {w2_jitter_samples!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rec = rt_record(ps)
    N = ps.observer.delay_samples
    fields = "\n".join(f"    ocm_real {name};" for name in RT_FIELDS)
    prov = re.sub(r"\*/", "* /", ps.provenance or "(no provenance)")[:2000]
    h = (_HEADER.replace("@ID@", ps.id.replace("*/", "* /")).replace("@PROV@", "Provenance: " + prov)
         .replace("@REAL@", real).replace("@N@", str(N)).replace("@NRING@", str(ring_length(N, w2_jitter_samples)))
         .replace("@NFIELDS@", str(len(RT_FIELDS))).replace("@FIELDS@", fields))  # fmt: skip
    values = ",\n".join(f"    {_literal(v, real)} /* {name} */" for name, v in zip(RT_FIELDS, rec))
    load = "\n".join(f"    p->{name} = (ocm_real)rec[{j}];" for j, name in enumerate(RT_FIELDS))
    c = _SOURCE.replace("@VALUES@", values).replace("@LOAD@", load).replace("@FABS@", "fabsf" if real == "float" else "fabs")
    ph, pc = out / "ocm_rt.h", out / "ocm_rt.c"
    ph.write_text(h)
    pc.write_text(c)
    return ph, pc


def c_compiler() -> list[str] | None:
    """The command of a C compiler: the system's (``cc``, ``gcc`` or ``clang``), else the one
    the ``ziglang`` wheel brings (``python -m ziglang cc``; `make install` adds it on a machine
    without a compiler), else None."""
    for cc in ("cc", "gcc", "clang"):
        if shutil.which(cc):
            return [cc]
    import importlib.util
    import sys

    if importlib.util.find_spec("ziglang") is not None:
        return [sys.executable, "-m", "ziglang", "cc"]
    return None


_CFLAGS = ["-std=c99", "-O2", "-ffp-contract=off", "-Wall", "-Wextra", "-Werror"]


def build_shared(src_dir: Path, lib: Path) -> Path:
    """Compile the exported module into a shared library (for ctypes)."""
    cc = c_compiler()
    if cc is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) on PATH")
    src_dir = Path(src_dir)
    cmd = [*cc, *_CFLAGS, "-shared", "-fPIC", str(src_dir / "ocm_rt.c"), "-o", str(lib), "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"compiling the exported C failed ({' '.join(cmd)}):\n{r.stderr}")
    return lib


def _ops_per_tick(c_source: str) -> dict:
    """Floating-point operations in the source of one slot's tick: a static count of the
    arithmetic operators (negation included) and of the comparisons in the body of slot_step,
    every branch counted (a cross-fade runs two slots plus the blend)."""
    start = c_source.index("static ocm_real slot_step")
    body = c_source[c_source.index("{", start) : c_source.index("void ocm_rt_step")]
    body = re.sub(r"/\*.*?\*/", "", body, flags=re.S)
    body = body.replace("->", ".").replace("*u_out", "u_out").replace("+= 1u", "")
    body = re.sub(r"#if.*?#endif", "", body, flags=re.S)  # the ring: a load and a store
    calls = body.count("finite_(")  # x - x == 0 each
    minmax = body.count("OCM_MIN(") + body.count("OCM_MAX(")  # one comparison each
    arith = len(re.findall(r"[+\-*/](?![+\-=])", body)) + calls + body.count("OCM_FABS(")
    compares = len(re.findall(r"[<>]=?|==|!=", body)) + calls + minmax
    return {"arithmetic_per_slot": arith, "comparisons_per_slot": compares}


def report(src_dir: Path) -> dict:
    """Code size (source, and the object's text if a compiler is there), operations per tick,
    and the measured time per tick of the C step on this machine."""
    src_dir = Path(src_dir)
    c = (src_dir / "ocm_rt.c").read_text()
    h = (src_dir / "ocm_rt.h").read_text()
    real = "float" if "typedef float ocm_real;" in h else "double"
    out = {"source_bytes": len(c) + len(h), "real": real, **_ops_per_tick(c)}
    cc = c_compiler()
    if cc is None:
        out["note"] = "no C compiler on PATH: object size and time per tick not measured"
        return out
    with tempfile.TemporaryDirectory() as d:
        obj = Path(d) / "ocm_rt.o"
        subprocess.run([*cc, *_CFLAGS, "-c", str(src_dir / "ocm_rt.c"), "-o", str(obj)], check=True,
                       capture_output=True, text=True)  # fmt: skip
        size = shutil.which("size")
        if size:
            r = subprocess.run([size, str(obj)], capture_output=True, text=True, check=True)
            text, data, bss = (int(v) for v in r.stdout.splitlines()[1].split()[:3])
            out.update(object_text_bytes=text, object_data_bytes=data + bss)
        else:
            out["object_bytes"] = obj.stat().st_size
        bench = Path(d) / "bench.c"
        bench.write_text(_BENCH.replace("R0(", "(ocm_real)("))
        exe = Path(d) / "bench"
        subprocess.run([*cc, *_CFLAGS, "-I", str(src_dir), str(bench), str(src_dir / "ocm_rt.c"), "-o", str(exe), "-lm"],
                       check=True, capture_output=True, text=True)  # fmt: skip
        r = subprocess.run([str(exe)], capture_output=True, text=True, check=False, timeout=120)
        out["ns_per_tick"] = float(r.stdout.strip())
        out["compiler"] = " ".join(cc)
        out["cflags"] = " ".join(_CFLAGS)
    return out
