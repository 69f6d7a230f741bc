"""Third-party plant models as FMUs (``[plant] model = "fmu"``): a co-simulation FMU of FMI 2.0
or 3.0 stepped inside the compiled closed loop.

FMPy reads and checks the model description, unpacks the FMU and runs the life cycle of each
instance (instantiate, initialise with the start values, reset, free). The ticks do not go
through FMPy's convenience calls (ctypes arrays made on every call, about 20 us a step): the
loop's kernels call the FMU's own ``SetReal``/``SetFloat64``, ``DoStep`` and
``GetReal``/``GetFloat64`` by their addresses from compiled code, with the value references
and values at addresses the loop's banks hold, so a tick costs the FMU's own work and a few
nanoseconds (``benchmarks/fmu.py`` measures it against an empty FMU).

The plant section of the loop's parameters holds, per vehicle, after the two-mass fields, the
FMU's instance and functions, the value references and what differs between FMUs
(``PARAM_FIELDS``); its state holds, per vehicle, what the FMU gave at the last step
(``w1``, ``w2``, ``T_gear``, ``T_mot``), a scratch value, the FMU's time, the worst status it
returned and FMI 3's flags. The FMU's own state lives in the FMU: a loop with an FMU plant runs
forward only (:class:`FmuInstances` checks it), and its state cannot be copied into another run.

Model exchange FMUs are not run (FMPy's solver would sit outside the compiled loop): the error
says so. The compiled kernels (:func:`fmu_step`, :func:`fmu_outputs`) are one code for every
FMU, in the loop's own runners: numba caches them on disk with the built-in models' (before
2026-12-25 they were generated per FMU with its addresses in the code and compiled with the
whole loop in every process, 7 - 11 s before an FMU's first tick).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import shutil
import tempfile
import weakref
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from sim.config import FmuConfig, PlantConfig
from sim.layout import at
from sim.plugins import PluginError
from sim.userplant import N_BASE

__all__ = ["FmuError", "FmuPlant", "FmuInstances", "load_fmu", "STATE_FIELDS", "PARAM_FIELDS", "FMI_ERROR", "fmu_step",
           "fmu_outputs"]

#: the loop's plant state of an FMU vehicle
STATE_FIELDS = ("w1", "w2", "T_gear", "T_mot", "scratch", "t", "status", "flags")
(X_W1, X_W2, X_TG, X_TM, X_U, X_T, X_ST, X_FL) = range(len(STATE_FIELDS))
#: a status at or above this (fmi2Discard / fmi3Discard) stops the FMU's vehicle
FMI_ERROR = 2
_STATUS = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}

#: the FMU's fields of the plant parameter record, after the two-mass fields (N_BASE)
PARAM_FIELDS = ("instance", "set", "get", "do_step", "value_references", "flags", "has_load", "has_brake", "n_outputs",
                "fmi3", "steps_per_tick")  # fmt: skip
(P_INST, P_SET, P_GET, P_STEP, P_VR, P_FLAGS, P_HAS_LOAD, P_HAS_BRAKE, P_NOUT, P_FMI3, P_STEPS) = (
    N_BASE + j for j in range(len(PARAM_FIELDS)))  # fmt: skip


class FmuError(PluginError):
    """An FMU that cannot be used or failed; the message names the file and what is wrong (a
    :class:`sim.plugins.PluginError`: the CLI exits 2 on it, as on any plug-in that cannot be
    used)."""


def _real_type(v, version: str) -> bool:
    return v.type == ("Real" if version.startswith("2") else "Float64")


@dataclass(eq=False)
class FmuPlant:
    """An FMU checked against its ``[plant.fmu]`` section and unpacked (one per file, config
    and process; :func:`load_fmu`)."""

    path: Path
    cfg: FmuConfig
    fmi_version: str
    guid: str
    model_identifier: str
    unzip_dir: str
    vr_inputs: tuple[int, ...]  # torque, load, brake (the mapped ones)
    has_load: bool
    has_brake: bool
    vr_outputs: tuple[int, ...]  # w1, w2, T_gear (, T_mot)
    vr_params: dict[str, int]
    name: str = "fmu plant"
    state_fields: tuple[str, ...] = STATE_FIELDS
    param_fields: tuple[str, ...] = PARAM_FIELDS

    def __post_init__(self):
        self._vr = np.array(self.vr_inputs + self.vr_outputs, dtype=np.uint32)  # kept alive: its address is in the bank
        self._flags = np.zeros(4, dtype=np.uint8)
        self._lib = None
        self._finalizer = weakref.finalize(self, shutil.rmtree, self.unzip_dir, True)

    # --- instances -----------------------------------------------------------------------
    def _slave(self, name: str):
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi3 import FMU3Slave

        cls = FMU2Slave if self.fmi_version.startswith("2") else FMU3Slave
        try:
            s = cls(guid=self.guid, unzipDirectory=self.unzip_dir, modelIdentifier=self.model_identifier,
                    instanceName=name)  # fmt: skip
            s.instantiate()
        except Exception as e:
            raise FmuError(f"{self.path}: cannot be instantiated: {type(e).__name__}: {e}") from None
        if self._lib is None:
            # a handle of our own for the process: FMPy's freeInstance unloads the library once
            # no instance holds it, and the compiled kernels call into it by address
            self._lib = ctypes.CDLL(s.dll._name)
        return s

    def initialise(self, s) -> None:
        """Initialisation mode with the start values of ``[plant.fmu] parameters``."""
        try:
            if self.fmi_version.startswith("2"):
                s.setupExperiment(startTime=0.0)
                s.enterInitializationMode()
                if self.cfg.parameters:
                    s.setReal([self.vr_params[n] for n in self.cfg.parameters], list(self.cfg.parameters.values()))
                s.exitInitializationMode()
            else:
                s.enterInitializationMode(startTime=0.0)
                if self.cfg.parameters:
                    s.setFloat64([self.vr_params[n] for n in self.cfg.parameters], list(self.cfg.parameters.values()))
                s.exitInitializationMode()
        except Exception as e:
            raise FmuError(f"{self.path}: initialisation failed: {type(e).__name__}: {e}") from None

    def outputs_of(self, s) -> np.ndarray:
        try:
            get = s.getReal if self.fmi_version.startswith("2") else s.getFloat64
            return np.array(get(list(self.vr_outputs)), dtype=np.float64)
        except Exception as e:
            raise FmuError(f"{self.path}: its outputs cannot be read: {type(e).__name__}: {e}") from None

    def instantiate(self, n: int) -> "FmuInstances":
        return FmuInstances(self, [self._slave(f"{self.model_identifier}_{j}") for j in range(n)])

    # --- compiled kernels ----------------------------------------------------------------
    @functools.cached_property
    def functions(self) -> tuple[int, int, int]:
        """The addresses of the FMU's ``fmi2SetReal``, ``fmi2GetReal``, ``fmi2DoStep`` (FMI 2)
        or ``fmi3SetFloat64``, ``fmi3GetFloat64``, ``fmi3DoStep`` (FMI 3), which the compiled
        kernels call (:func:`fmu_step`)."""
        if self._lib is None:
            self.instantiate(1).free()
        names = (("fmi2SetReal", "fmi2GetReal", "fmi2DoStep") if self.fmi_version.startswith("2") else
                 ("fmi3SetFloat64", "fmi3GetFloat64", "fmi3DoStep"))  # fmt: skip
        out = []
        for n in names:
            try:
                f = getattr(self._lib, n)
            except AttributeError:
                raise FmuError(f"{self.path}: its binary has no function {n}") from None
            out.append(_bank_address(ctypes.cast(f, ctypes.c_void_p).value, f"{self.path}: {n}"))
        return tuple(out)

    def param_row(self, instance_address: int) -> list[float]:
        """The plant parameters of one vehicle after the two-mass fields (``PARAM_FIELDS``):
        its instance, the FMU's functions, the value references and the FMI 3 flags by their
        addresses, and what the kernels branch on."""
        return [float(instance_address), *map(float, self.functions), float(_bank_address(self._vr.ctypes.data, "value references")),
                float(_bank_address(self._flags.ctypes.data, "flags")), float(self.has_load), float(self.has_brake),
                float(len(self.vr_outputs)), 0.0 if self.fmi_version.startswith("2") else 1.0,
                float(self.cfg.steps_per_tick)]  # fmt: skip


def _bank_address(a, what: str) -> int:
    """An address, checked to be held exactly by the float64 parameter bank."""
    a = int(a or 0)
    if a == 0 or a >= 2**53:
        raise FmuError(f"{what}: address {a:#x} cannot be held in the parameter bank")
    return a


# --- the compiled kernels of every FMU ----------------------------------------------------------
# One code for every FMU, cached by numba like the built-in models' kernels: what differs
# between FMUs (the library's functions, the instance, the value references, the FMI version,
# the inputs mapped, the steps per tick) is read from the vehicle's parameter record, and the
# FMU's C functions are called by address (the intrinsics below emit the indirect call with
# the FMI's C types: pointers, size_t, doubles and ints as such; fmi3Boolean, a C bool, passed
# as an int of value 0 or 1, which the 64-bit calling conventions pass in the same register).

_I8P, _I32, _I64, _F64 = ir.IntType(8).as_pointer(), ir.IntType(32), ir.IntType(64), ir.DoubleType()


def _c_call(context, builder, sig, args, kinds: str):
    """Call the C function at address args[0] with args[1:], of the C kinds ``kinds`` (p:
    pointer, n: size_t, d: double, i: int), returning an int32."""
    ll = {"p": _I8P, "n": _I64, "d": _F64, "i": _I32}
    vals = []
    for k, v, ty in zip(kinds, args[1:], sig.args[1:]):
        if k == "d":
            vals.append(context.cast(builder, v, ty, types.float64))
        else:
            v = context.cast(builder, v, ty, types.int64)
            vals.append(builder.inttoptr(v, _I8P) if k == "p" else builder.trunc(v, _I32) if k == "i" else v)
    fnty = ir.FunctionType(_I32, [ll[k] for k in kinds])
    fn = builder.inttoptr(context.cast(builder, args[0], sig.args[0], types.int64), fnty.as_pointer())
    return builder.call(fn, vals)


def _typed(kinds: str, *tys):
    """The intrinsic's signature and code: an int32 from the C function at tys[0]."""
    if len(tys) != len(kinds) + 1 or not all(isinstance(t, (types.Integer, types.Float)) for t in tys):
        return None
    return types.int32(*tys), lambda context, builder, sig, args: _c_call(context, builder, sig, args, kinds)


#: the C kinds of the calls: fmi2SetReal / fmi2GetReal (instance, vr*, nvr, value*); fmi2DoStep
#: (instance, t, h, noSetPrior); fmi3SetFloat64 / fmi3GetFloat64 (instance, vr*, nvr, values*,
#: nValues); fmi3DoStep (instance, t, h, noSetPrior, eventHandlingNeeded*, terminateSimulation*,
#: earlyReturn*, lastSuccessfulTime*)
_FMI2_VALUES, _FMI2_DO_STEP, _FMI3_VALUES, _FMI3_DO_STEP = "ppnp", "pddi", "ppnpn", "pddipppp"


@intrinsic
def _fmi2_values_c(typingctx, fn, inst, vr, nvr, value):
    return _typed(_FMI2_VALUES, fn, inst, vr, nvr, value)


@intrinsic
def _fmi2_do_step_c(typingctx, fn, inst, t, h, no_prior):
    return _typed(_FMI2_DO_STEP, fn, inst, t, h, no_prior)


@intrinsic
def _fmi3_values_c(typingctx, fn, inst, vr, nvr, values, n_values):
    return _typed(_FMI3_VALUES, fn, inst, vr, nvr, values, n_values)


@intrinsic
def _fmi3_do_step_c(typingctx, fn, inst, t, h, no_prior, event, terminate, early, last_time):
    return _typed(_FMI3_DO_STEP, fn, inst, t, h, no_prior, event, terminate, early, last_time)


def _c_python(kinds: str):
    """The same call from Python (``NUMBA_DISABLE_JIT``, the interpreted loop)."""
    ct = {"p": ctypes.c_void_p, "n": ctypes.c_size_t, "d": ctypes.c_double, "i": ctypes.c_int32}
    proto = ctypes.CFUNCTYPE(ctypes.c_int32, *(ct[k] for k in kinds))

    def call(fn, *args):
        return proto(int(fn))(*(float(a) if k == "d" else int(a) for k, a in zip(kinds, args)))

    return call


if numba.config.DISABLE_JIT:
    _fmi2_values, _fmi2_do_step, _fmi3_values, _fmi3_do_step = map(_c_python, (_FMI2_VALUES, _FMI2_DO_STEP, _FMI3_VALUES,
                                                                               _FMI3_DO_STEP))  # fmt: skip
else:
    _fmi2_values, _fmi2_do_step, _fmi3_values, _fmi3_do_step = _fmi2_values_c, _fmi2_do_step_c, _fmi3_values_c, _fmi3_do_step_c


@njit(cache=True, error_model="numpy", _nrt=False, no_cpython_wrapper=True)
def _values(fmi3, fn, inst, vr, value):
    """Set or get one real value (``fn``: the FMU's set or get) at address ``value``."""
    if fmi3:
        return _fmi3_values(fn, inst, vr, 1, value, 1)
    return _fmi2_values(fn, inst, vr, 1, value)


@njit(cache=True, error_model="numpy", _nrt=False, no_cpython_wrapper=True)
def fmu_step(P, pb, X, xb, W, i, Tref, Tl, Tb, h):
    """One tick of the FMU of lane i: its inputs set, ``steps_per_tick`` doSteps, its outputs
    read into the plant state (NaN from the first failed step on: the FMU is not called again)."""
    ist = at(xb, X_ST, W, i)
    if X[ist] >= FMI_ERROR:
        for j in range(X_U):
            X[at(xb, j, W, i)] = np.nan
        return
    inst = np.int64(P[at(pb, P_INST, W, i)])
    fset = np.int64(P[at(pb, P_SET, W, i)])
    fget = np.int64(P[at(pb, P_GET, W, i)])
    fstep = np.int64(P[at(pb, P_STEP, W, i)])
    vr = np.int64(P[at(pb, P_VR, W, i)])
    fl = np.int64(P[at(pb, P_FLAGS, W, i)])
    fmi3 = P[at(pb, P_FMI3, W, i)] != 0.0
    n_out = np.int64(P[at(pb, P_NOUT, W, i)])
    steps = np.int64(P[at(pb, P_STEPS, W, i)])
    base = np.int64(X.ctypes.data)
    iu = at(xb, X_U, W, i)
    it = at(xb, X_T, W, i)
    scratch = base + 8 * np.int64(iu)
    st = 0
    # the inputs in the order of vr_inputs: the torque, then the load and the brake if mapped
    X[iu] = Tref
    st = max(st, _values(fmi3, fset, inst, vr, scratch))
    k = 1
    if P[at(pb, P_HAS_LOAD, W, i)] != 0.0:
        X[iu] = Tl
        st = max(st, _values(fmi3, fset, inst, vr + 4 * k, scratch))
        k += 1
    if P[at(pb, P_HAS_BRAKE, W, i)] != 0.0:
        X[iu] = Tb
        st = max(st, _values(fmi3, fset, inst, vr + 4 * k, scratch))
        k += 1
    t = X[it]
    hs = h / steps
    for s in range(steps):
        if fmi3:
            st = max(st, _fmi3_do_step(fstep, inst, t, hs, 1, fl, fl + 1, fl + 2, scratch))
        else:
            st = max(st, _fmi2_do_step(fstep, inst, t, hs, 1))
        if st >= FMI_ERROR:
            break
        t = t + hs
    X[it] = t
    if st < FMI_ERROR:
        # the outputs in the order of vr_outputs: w1, w2, T_gear (, T_mot), the state's first fields
        for j in range(n_out):
            st = max(st, _values(fmi3, fget, inst, vr + 4 * (k + j), base + 8 * np.int64(at(xb, j, W, i))))
        if n_out == 3:
            X[at(xb, X_TM, W, i)] = Tref
    X[ist] = max(X[ist], float(st))


@njit(cache=True, error_model="numpy", _nrt=False, no_cpython_wrapper=True)
def fmu_outputs(P, pb, X, xb, W, i, Tl, Tb):
    """(T_gear, T_load, T_mot): the load is what was fed to the FMU (an FMU without load
    inputs keeps its load to itself)."""
    load = Tl if P[at(pb, P_HAS_LOAD, W, i)] != 0.0 else 0.0
    brake = Tb if P[at(pb, P_HAS_BRAKE, W, i)] != 0.0 else 0.0
    return X[at(xb, X_TG, W, i)], load + brake, X[at(xb, X_TM, W, i)]


class FmuInstances:
    """The FMU instances of one loop's vehicles: their addresses (for the parameter bank), a
    reset to the start (:meth:`initial_rows`) and the tick they are at."""

    def __init__(self, plant: FmuPlant, slaves: list):
        self.plant, self.slaves, self.k = plant, slaves, 0
        self.addresses = []
        for s in slaves:
            self.addresses.append(_bank_address(ctypes.cast(s.component, ctypes.c_void_p).value, f"{plant.path}: instance"))
        self._fin = weakref.finalize(self, FmuInstances._free_all, list(slaves))

    @staticmethod
    def _free_all(slaves) -> None:
        for s in slaves:
            try:
                s.terminate()
            except Exception:  # noqa: BLE001 - an FMU in error may refuse to terminate
                pass
            try:
                s.freeInstance()
            except Exception:  # noqa: BLE001
                pass

    def free(self) -> None:
        self._fin()

    def initial_rows(self) -> np.ndarray:
        """Reset and initialise every instance; its plant state rows (outputs at t = 0)."""
        rows = np.zeros((len(self.slaves), len(STATE_FIELDS)))
        for j, s in enumerate(self.slaves):
            if self.k != 0 or getattr(s, "_ocm_initialised", False):
                try:
                    s.reset()
                except Exception as e:
                    raise FmuError(f"{self.plant.path}: reset failed: {type(e).__name__}: {e}") from None
            self.plant.initialise(s)
            s._ocm_initialised = True
            y = self.plant.outputs_of(s)
            if not np.all(np.isfinite(y)):
                raise FmuError(f"{self.plant.path}: its outputs are not finite after initialisation: "
                               f"{dict(zip(self.plant.output_names, y.tolist()))}")  # fmt: skip
            rows[j, : y.size] = y
            if y.size == 3:
                rows[j, X_TM] = 0.0
        self.k = 0
        return rows

    def check(self, k0: int) -> None:
        if k0 != self.k:
            raise FmuError(f"{self.plant.path}: the FMU is at tick {self.k}, the run asks for tick {k0}: a loop with an "
                           "FMU plant runs forward only (its state lives in the FMU)")  # fmt: skip

    def after(self, k1: int, status: np.ndarray, t: np.ndarray) -> None:
        """The FMU ran to tick ``k1``; a lane whose status reached FMI_ERROR is an error."""
        self.k = k1
        bad = np.flatnonzero(status >= FMI_ERROR)
        if bad.size:
            j = int(bad[0])
            raise FmuError(f"{self.plant.path}: doStep of vehicle {j} returned {_STATUS.get(int(status[j]), status[j])} "
                           f"at t = {t[j]:.6g} s; the run stops")  # fmt: skip


_LOADED: dict[tuple, FmuPlant] = {}


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_fmu(cfg: PlantConfig) -> FmuPlant:
    """The :class:`FmuPlant` of a ``model = "fmu"`` plant: checked and unpacked once per file
    content, section and process (the key holds the file's SHA-256 and the section, so an edited
    FMU is loaded again)."""
    from fmpy import extract, read_model_description

    if cfg.model != "fmu" or cfg.fmu is None:
        raise ValueError(f'not an FMU plant: model = "{cfg.model}"')
    f = cfg.fmu
    path = Path(f.path)
    if not path.is_file():
        raise FmuError(f"[plant.fmu] path: {path}: no such FMU file")
    key = (str(path.resolve()), _digest(path), f.model_dump_json())
    if key in _LOADED:
        return _LOADED[key]
    try:
        md = read_model_description(str(path), validate=True)
    except Exception as e:
        raise FmuError(f"{path}: not a valid FMU: {type(e).__name__}: {e}") from None
    version = str(md.fmiVersion)
    if version not in ("2.0", "3.0"):
        raise FmuError(f"{path}: FMI {version}; co-simulation FMUs of FMI 2.0 and 3.0 are supported")
    if md.coSimulation is None:
        kinds = "model exchange" if md.modelExchange is not None else "no co-simulation"
        raise FmuError(f"{path}: a {kinds} FMU; only co-simulation FMUs are run (the FMU's own solver steps inside "
                       "the compiled loop; FMPy's solver for model exchange would sit outside it)")  # fmt: skip
    by_name = {v.name: v for v in md.modelVariables}

    def var(key: str, name: str, causality: tuple[str, ...]):
        v = by_name.get(name)
        if v is None:
            close = sorted(n for n in by_name if n.lower() == name.lower()) or sorted(by_name)[:12]
            raise FmuError(f"{path}: [plant.fmu] {key} = {name!r}: the FMU has no such variable (it has {close})")
        if v.causality not in causality:
            raise FmuError(f"{path}: [plant.fmu] {key} = {name!r} has causality {v.causality!r}, needs {'/'.join(causality)}")
        if not _real_type(v, version):
            raise FmuError(f"{path}: [plant.fmu] {key} = {name!r} is of type {v.type}, needs a real number")
        return int(v.valueReference)

    ins = [var("torque_input", f.torque_input, ("input",))]
    if f.load_input:
        ins.append(var("load_input", f.load_input, ("input",)))
    if f.brake_input:
        ins.append(var("brake_input", f.brake_input, ("input",)))
    outs = [var(k, getattr(f, k), ("output",)) for k in ("motor_speed", "wheel_speed", "shaft_torque")]
    if f.motor_torque:
        outs.append(var("motor_torque", f.motor_torque, ("output",)))
    params = {n: var(f"parameters.{n}", n, ("parameter", "input")) for n in f.parameters}
    tmp = tempfile.mkdtemp(prefix="ocm_fmu_")
    try:
        unzip = extract(str(path), unzipdir=tmp)
    except Exception as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise FmuError(f"{path}: cannot be unpacked: {type(e).__name__}: {e}") from None
    guid = md.guid if version.startswith("2") else md.instantiationToken
    plant = FmuPlant(path, f, version, guid, md.coSimulation.modelIdentifier, unzip, tuple(ins), bool(f.load_input),
                     bool(f.brake_input), tuple(outs), params, name=f"FMU {path.name}")  # fmt: skip
    plant.output_names = [getattr(f, k) for k in ("motor_speed", "wheel_speed", "shaft_torque", "motor_torque") if getattr(f, k)]
    # one instance now: the binary loads for this platform, the start values take, outputs are finite
    probe = plant.instantiate(1)
    try:
        probe.initial_rows()
    finally:
        probe.free()
    _LOADED[key] = plant
    return plant

