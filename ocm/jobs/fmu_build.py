"""Test FMUs built here from C: a two-mass drive train with backlash (the built-in ``two_mass``
model's equations, RK4 like the built-in loop) and a three-mass one (motor, wheels, vehicle body
on the tyre), as co-simulation FMUs of FMI 2.0 (the C wrapper below) or FMI 3.0 (FMPy's
template, :func:`fmpy.template.create_fmu`, with this model's doStep put in), compiled with the
system C compiler (or zig's, as for the C export) into the binary of this platform.

The FMUs take the torque demand ``T_ref`` (the motor's torque loop is inside, as in the built-in
plants), the load ``T_load`` and the brake torque ``T_brake``; they give ``w1``, ``w2``
(motor-referred), the shaft torque ``T_gear`` and the motor torque ``T_mot``. Parameters by
name (``J1``, ``J2``, ``C``, ``d``, ``phiB``, ``wm2``, ``zw2``, ``c1``, ``c2``, ``cc2``, and for
the three-mass ``J3``, ``Ct``, ``dt``); ``fail_at`` and ``nan_at`` make a doStep fail, or the
wheel-speed output NaN, from that time on (for the tests of bad FMUs).
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
import uuid
from datetime import datetime, timezone
import zipfile
from pathlib import Path

__all__ = ["build_fmu", "KINDS", "PARAMETERS"]

KINDS = ("two_mass", "three_mass", "empty")

#: parameters with their defaults (the paper plant's numbers, motor-referred SI)
PARAMETERS = {
    "J1": 0.1, "J2": 1.7666666666666668, "C": 183.0811616402076, "d": 0.05, "phiB": 0.02,
    "wm2": (2 * 3.141592653589793 * 40.0) ** 2, "zw2": 2 * 0.7 * 2 * 3.141592653589793 * 40.0,
    "c1": 0.0, "c2": 0.0, "cc2": 0.0, "J3": 1.5, "Ct": 3000.0, "dt": 2.0, "fail_at": 1e30, "nan_at": 1e30,
}  # fmt: skip
_INPUTS = ("T_ref", "T_load", "T_brake")
_OUTPUTS = ("w1", "w2", "T_gear", "T_mot")
_STATES = ("x_w1", "x_w2", "x_dphi", "x_Tm", "x_dTm", "x_w3", "x_phit")

# the model, shared by both wrappers: fields of struct M, one RK4 step of length h
_CORE = r"""
#include <math.h>
#include <string.h>
#define NX 7
typedef struct { double J1, J2, C, d, phiB, wm2, zw2, c1, c2, cc2, J3, Ct, dt, fail_at, nan_at; } Par;
static double shaft(double dphi, double dw, const Par* p) {
    if (dphi > p->phiB) return p->C * (dphi - p->phiB) + p->d * dw;
    if (dphi < -p->phiB) return p->C * (dphi + p->phiB) + p->d * dw;
    return 0.0;
}
static double clip(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }
static void deriv(const Par* p, const double* x, double Tref, double Tl, double Tb, double h, double* dx) {
    double T = shaft(x[2], x[0] - x[1], p);
#if THREE_MASS
    double Tt = p->Ct * x[6] + p->dt * (x[1] - x[5]);
    dx[0] = (x[3] - T) / p->J1;
    dx[1] = (T - Tt - p->c1 * x[1]) / p->J2;
    dx[5] = (Tt - Tl - p->c2 * x[5] * fabs(x[5]) - (p->cc2 + Tb) * tanh(x[5] / 0.1)) / p->J3;
    dx[6] = x[1] - x[5];
#else
    double slope = p->J2 / h;
    double dw2 = T - Tl - p->c1 * x[1] - (p->c2 * x[1] * fabs(x[1]) + clip(x[1] * slope, -(p->cc2 + Tb), p->cc2 + Tb));
    dx[0] = (x[3] - T) * (1.0 / p->J1);
    dx[1] = dw2 * (1.0 / p->J2);
    dx[5] = 0.0;
    dx[6] = 0.0;
#endif
    dx[2] = x[0] - x[1];
    dx[3] = x[4];
    dx[4] = p->wm2 * (Tref - x[3]) - p->zw2 * x[4];
}
static void rk4(const Par* p, double* x, double Tref, double Tl, double Tb, double h) {
    double a[NX], b[NX], c[NX], e[NX], y[NX];
    int j;
    deriv(p, x, Tref, Tl, Tb, h, a);
    for (j = 0; j < NX; j++) y[j] = x[j] + 0.5 * h * a[j];
    deriv(p, y, Tref, Tl, Tb, h, b);
    for (j = 0; j < NX; j++) y[j] = x[j] + 0.5 * h * b[j];
    deriv(p, y, Tref, Tl, Tb, h, c);
    for (j = 0; j < NX; j++) y[j] = x[j] + h * c[j];
    deriv(p, y, Tref, Tl, Tb, h, e);
    for (j = 0; j < NX; j++) x[j] = x[j] + h / 6.0 * (a[j] + 2.0 * b[j] + 2.0 * c[j] + e[j]);
}
"""

_FMI2 = r"""
#include <stdlib.h>
#include "fmi2Functions.h"
#define GUID "@GUID@"
typedef struct {
    Par p; double x[NX]; double u[3]; double t;
    fmi2CallbackFunctions cb; fmi2String name;
} Inst;
enum { VR_T_ref, VR_T_load, VR_T_brake, VR_w1, VR_w2, VR_T_gear, VR_T_mot, VR_PAR0 };
#define NPAR 15
static double* par(Inst* m, fmi2ValueReference vr) { return vr >= VR_PAR0 && vr < VR_PAR0 + NPAR ? ((double*)&m->p) + (vr - VR_PAR0) : NULL; }
static void defaults(Inst* m) {
    static const double d[NPAR] = {@DEFAULTS@};
    memcpy(&m->p, d, sizeof d); memset(m->x, 0, sizeof m->x); memset(m->u, 0, sizeof m->u); m->t = 0.0;
}
static double out(Inst* m, fmi2ValueReference vr) {
    switch (vr) {
    case VR_w1: return m->x[0];
    case VR_w2: return m->t >= m->p.nan_at ? NAN : m->x[1];  /* a wheel-speed output that fails */
    case VR_T_gear: return shaft(m->x[2], m->x[0] - m->x[1], &m->p);
    case VR_T_mot: return m->x[3];
    default: return NAN;
    }
}
const char* fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char* fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) { (void)c; (void)on; (void)n; (void)cat; return fmi2OK; }
fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String loc, const fmi2CallbackFunctions* cb, fmi2Boolean vis, fmi2Boolean log) {
    (void)loc; (void)vis; (void)log;
    if (type != fmi2CoSimulation || !guid || strcmp(guid, GUID) != 0) return NULL;
    Inst* m = (Inst*)calloc(1, sizeof(Inst));
    if (!m) return NULL;
    if (cb) m->cb = *cb;
    m->name = name;
    defaults(m);
    return m;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol, fmi2Real t0, fmi2Boolean stopDef, fmi2Real t1) {
    (void)tolDef; (void)tol; (void)stopDef; (void)t1; ((Inst*)c)->t = t0; return fmi2OK; }
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { defaults((Inst*)c); return fmi2OK; }
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    Inst* m = (Inst*)c; size_t i;
    for (i = 0; i < n; i++) {
        double* q = par(m, vr[i]);
        if (q) v[i] = *q;
        else if (vr[i] <= VR_T_brake) v[i] = m->u[vr[i]];
        else if (vr[i] <= VR_T_mot) v[i] = out(m, vr[i]);
        else return fmi2Error;
    }
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    Inst* m = (Inst*)c; size_t i;
    for (i = 0; i < n; i++) {
        double* q = par(m, vr[i]);
        if (q) *q = v[i];
        else if (vr[i] <= VR_T_brake) m->u[vr[i]] = v[i];
        else return fmi2Error;
    }
    return fmi2OK;
}
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noPrior) {
    Inst* m = (Inst*)c; (void)noPrior;
    if (t >= m->p.fail_at) return fmi2Error;
#if EMPTY
    (void)h;
#else
    rk4(&m->p, m->x, m->u[0], m->u[1], m->u[2], h);
#endif
    m->t = t + h;
    return fmi2OK;
}
#define NOTIMPL { return fmi2Error; }
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) { (void)c; (void)vr; (void)v; return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) { (void)c; (void)vr; (void)v; return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) { (void)c; (void)vr; (void)v; return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) { (void)c; (void)vr; (void)v; return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) { (void)c; (void)vr; (void)v; return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) { (void)c; (void)vr; (void)v; return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate* s) { (void)c; (void)s; NOTIMPL }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { (void)c; (void)s; NOTIMPL }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate* s) { (void)c; (void)s; NOTIMPL }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t* n) { (void)c; (void)s; (void)n; NOTIMPL }
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) { (void)c; (void)s; (void)b; (void)n; NOTIMPL }
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate* s) { (void)c; (void)b; (void)n; (void)s; NOTIMPL }
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu, const fmi2ValueReference z[], size_t nz, const fmi2Real dv[], fmi2Real dz[]) { (void)c; (void)u; (void)nu; (void)z; (void)nz; (void)dv; (void)dz; NOTIMPL }
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], const fmi2Real v[]) { (void)c; (void)vr; (void)n; (void)o; (void)v; NOTIMPL }
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], fmi2Real v[]) { (void)c; (void)vr; (void)n; (void)o; (void)v; NOTIMPL }
fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; NOTIMPL }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status* v) { (void)c; (void)k; (void)v; NOTIMPL }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real* v) { (void)c; (void)k; (void)v; NOTIMPL }
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer* v) { (void)c; (void)k; (void)v; NOTIMPL }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean* v) { (void)c; (void)k; (void)v; NOTIMPL }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String* v) { (void)c; (void)k; (void)v; NOTIMPL }
"""


def _fmi2_xml(name: str, guid: str) -> str:
    vars_ = []
    vr = 0
    for n in _INPUTS:
        vars_.append(f'<ScalarVariable name="{n}" valueReference="{vr}" causality="input" variability="continuous">'
                     f'<Real start="0.0"/></ScalarVariable>')  # fmt: skip
        vr += 1
    for n in _OUTPUTS:
        vars_.append(f'<ScalarVariable name="{n}" valueReference="{vr}" causality="output" variability="continuous" '
                     f'initial="calculated"><Real/></ScalarVariable>')  # fmt: skip
        vr += 1
    for n, v in PARAMETERS.items():
        vars_.append(f'<ScalarVariable name="{n}" valueReference="{vr}" causality="parameter" variability="fixed" '
                     f'initial="exact"><Real start="{v!r}"/></ScalarVariable>')  # fmt: skip
        vr += 1
    outs = "".join(f'<Unknown index="{len(_INPUTS) + j + 1}"/>' for j in range(len(_OUTPUTS)))
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="{name}" guid="{guid}" generationTool="ocm.jobs.fmu_build" numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="{name}" canHandleVariableCommunicationStepSize="true"/>
  <DefaultExperiment startTime="0.0" stopTime="1.0" stepSize="0.001"/>
  <ModelVariables>
    {chr(10).join("    " + v for v in vars_)}
  </ModelVariables>
  <ModelStructure><Outputs>{outs}</Outputs><InitialUnknowns>{outs}</InitialUnknowns></ModelStructure>
</fmiModelDescription>
"""


def _fmi3_source(name: str, tmp: Path) -> tuple[str, str]:
    """modelDescription.xml and model.c of FMPy's FMI 3.0 template for this model's variables,
    with the template's doStep and output getters replaced by the model's."""
    from fmpy.model_description import CoSimulation, DefaultExperiment, ModelDescription, ScalarVariable, Unknown
    from fmpy.template import create_fmu

    md = ModelDescription()
    md.fmiVersion = "3.0"
    md.modelName = name
    md.generationTool = "ocm.jobs.fmu_build (FMPy template)"
    md.instantiationToken = "{" + str(uuid.uuid4()) + "}"
    md.generationDateAndTime = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    md.coSimulation = CoSimulation(modelIdentifier=name)
    md.defaultExperiment = DefaultExperiment(startTime="0.0", stopTime="1.0", stepSize="1e-3")
    vr = 0
    for n, causality, start in ([("time", "independent", None)] + [(n, "input", "0.0") for n in _INPUTS] + [(n, "output", None) for n in _OUTPUTS]
                                + [(n, "parameter", repr(v)) for n, v in PARAMETERS.items()]
                                + [(n, "local", None) for n in _STATES]):  # fmt: skip
        v = ScalarVariable(name=n, valueReference=vr, type="Float64", causality=causality,
                           variability="fixed" if causality == "parameter" else "continuous")  # fmt: skip
        if start is not None:
            v.start = start
        if causality == "output":
            v.initial = "calculated"
        elif causality == "local":
            v.initial = "exact"
        if causality == "independent":
            v.variability = "continuous"
        md.modelVariables.append(v)
        if causality == "output":
            md.outputs.append(Unknown(index=vr + 1, variable=v))
        vr += 1
    create_fmu(md, tmp / "template.fmu")
    with zipfile.ZipFile(tmp / "template.fmu") as z:
        xml = z.read("modelDescription.xml").decode()
        c = z.read("sources/model.c").decode()
    # the template's doStep: the model's RK4 from the local state fields
    stub = c[c.index("fmi3Status fmi3DoStep("):]
    stub = stub[: stub.index("\n}\n") + 3]
    c = c.replace(stub, r"""fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 t, fmi3Float64 h,
    fmi3Boolean noPrior, fmi3Boolean* eventHandlingNeeded, fmi3Boolean* terminateSimulation,
    fmi3Boolean* earlyReturn, fmi3Float64* lastSuccessfulTime) {
    Model* m = (Model*)instance;
    Par p = {m->J1, m->J2, m->C, m->d, m->phiB, m->wm2, m->zw2, m->c1, m->c2, m->cc2, m->J3, m->Ct, m->dt, m->fail_at, m->nan_at};
    double x[NX] = {m->x_w1, m->x_w2, m->x_dphi, m->x_Tm, m->x_dTm, m->x_w3, m->x_phit};
    (void)noPrior;
    *eventHandlingNeeded = fmi3False; *terminateSimulation = fmi3False; *earlyReturn = fmi3False;
    if (t >= p.fail_at) { *lastSuccessfulTime = t; return fmi3Error; }
    rk4(&p, x, m->T_ref, m->T_load, m->T_brake, h);
    m->x_w1 = x[0]; m->x_w2 = x[1]; m->x_dphi = x[2]; m->x_Tm = x[3]; m->x_dTm = x[4]; m->x_w3 = x[5]; m->x_phit = x[6];
    m->time = t + h;
    m->w1 = x[0]; m->w2 = m->time >= p.nan_at ? NAN : x[1]; m->T_mot = x[3];  /* a wheel-speed output that fails */
    m->T_gear = shaft(x[2], x[0] - x[1], &p);
    *lastSuccessfulTime = m->time;
    return fmi3OK;
}
""")
    c = c.replace('#include "fmi3Functions.h"', '#include <stdlib.h>\n#include "fmi3Functions.h"\n' + _CORE, 1)
    return xml, c


def build_fmu(kind: str, out: Path, fmi_version: str = "2.0", *, name: str | None = None) -> Path:
    """Build the test FMU ``kind`` (:data:`KINDS`; ``empty``: a doStep that does nothing, for
    the overhead benchmark) for FMI ``fmi_version`` into ``out`` (a ``.fmu``)."""
    import platform

    from controller.export_c import c_compiler
    from fmpy import platform as fmpy_platform

    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if fmi_version not in ("2.0", "3.0"):
        raise ValueError(f"fmi_version must be '2.0' or '3.0', got {fmi_version!r}")
    cc = c_compiler()
    if cc is None:
        raise RuntimeError("building a test FMU needs a C compiler (cc, gcc, clang or the ziglang wheel)")
    name = name or f"ocm_{kind}_fmi{fmi_version[0]}"
    out = Path(out)
    headers = Path(__import__("fmpy").__file__).parent / "c-code"
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        root = tmp / "fmu"
        (root / "sources").mkdir(parents=True)
        flags = [f"-DTHREE_MASS={int(kind == 'three_mass')}", f"-DEMPTY={int(kind == 'empty')}"]
        if fmi_version == "2.0":
            guid = "{" + str(uuid.uuid4()) + "}"
            xml = _fmi2_xml(name, guid)
            src = _CORE + _FMI2.replace("@GUID@", guid).replace("@DEFAULTS@", ", ".join(repr(v) for v in PARAMETERS.values()))
            binary = "linux64" if platform.system() == "Linux" else fmpy_platform
            suffix = ".so" if platform.system() == "Linux" else (".dylib" if platform.system() == "Darwin" else ".dll")
        else:
            xml, src = _fmi3_source(name, tmp)
            arch = {"x86_64": "x86_64", "AMD64": "x86_64", "aarch64": "aarch64", "arm64": "aarch64"}[platform.machine()]
            osn = {"Linux": "linux", "Darwin": "darwin", "Windows": "windows"}[platform.system()]
            binary = f"{arch}-{osn}"
            suffix = {"linux": ".so", "darwin": ".dylib", "windows": ".dll"}[osn]
        (root / "modelDescription.xml").write_text(xml)
        (root / "sources" / "model.c").write_text(src)
        lib = root / "binaries" / binary / f"{name}{suffix}"
        lib.parent.mkdir(parents=True)
        cmd = [*cc, "-shared", "-fPIC", "-O2", "-std=c99", *flags, f"-I{headers}", "-o", str(lib),
               str(root / "sources" / "model.c"), "-lm"]  # fmt: skip
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"building {name} failed: {' '.join(cmd)}\n{r.stderr}")
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp_out = out.with_name(f".{out.name}.tmp")
        with zipfile.ZipFile(tmp_out, "w", zipfile.ZIP_DEFLATED) as z:
            for f in sorted(root.rglob("*")):
                if f.is_file():
                    z.write(f, f.relative_to(root).as_posix())
        shutil.move(str(tmp_out), out)
    return out


def parameters_for(plant, timing) -> dict[str, float]:
    """The test FMUs' parameters that make them the built-in ``two_mass`` model of ``plant``
    (its record: effective J2 with the lumped vehicle, the road load's viscous, quadratic and
    rolling terms); ``fail_at`` and ``nan_at`` left out."""
    from sim.plant import plant_record
    from sim.fields import PLANT_FIELDS

    two = plant.model_copy(update={"model": "two_mass", "user": None, "fmu": None})
    r = dict(zip(PLANT_FIELDS, plant_record(two, timing)))
    return {"J1": 1.0 / r["iJ1"], "J2": 1.0 / r["iJ2"], "C": r["C"], "d": r["d"], "phiB": r["phiB"], "wm2": r["wm2"],
            "zw2": r["zw2"], "c1": r["c1"], "c2": r["c2"], "cc2": r["cc2"]}  # fmt: skip


def main(argv=None) -> None:
    """``python -m ocm.jobs.fmu_build DIR``: every test FMU (two- and three-mass, FMI 2.0 and
    3.0, and the empty one of the overhead benchmark) into DIR."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        raise SystemExit("usage: python -m ocm.jobs.fmu_build DIR")
    for kind in KINDS:
        for v in ("2.0", "3.0"):
            print(build_fmu(kind, Path(args[0]) / f"ocm_{kind}_fmi{v[0]}.fmu", v))


if __name__ == "__main__":  # pragma: no cover
    main()
