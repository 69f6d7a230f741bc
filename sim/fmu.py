"""Third-party plant models as FMUs (``[plant] model = "fmu"``): a co-simulation FMU of FMI 2.0
or 3.0 stepped inside the compiled closed loop.

FMPy reads and checks the model description, unpacks the FMU and runs the life cycle of each
instance (instantiate, initialise with the start values, reset, free). The ticks do not go
through FMPy's convenience calls (ctypes arrays made on every call, about 20 us a step): the
loop's kernels call the FMU's own ``SetReal``/``SetFloat64``, ``DoStep`` and
``GetReal``/``GetFloat64`` through their ctypes function pointers from compiled code, on value
references fixed at compile time and values that live in the loop's state bank, so a tick
costs the FMU's own work and a few nanoseconds (``benchmarks/fmu.py`` measures it against an
empty FMU).

The plant section of the loop's state holds, per vehicle, what the FMU gave at the last step
(``w1``, ``w2``, ``T_gear``, ``T_mot``), a scratch value, the FMU's time, the worst status it
returned and FMI 3's flags. The FMU's own state lives in the FMU: a loop with an FMU plant runs
forward only (:class:`FmuInstances` checks it), and its state cannot be copied into another run.

Model exchange FMUs are not run (FMPy's solver would sit outside the compiled loop): the error
says so. The compiled kernels are built once per FMU file and process (they call into the
FMU's library, which numba cannot cache).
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

import numpy as np
from numba import njit

from sim.config import FmuConfig, PlantConfig
from sim.layout import at
from sim.plugins import PluginError
from sim.userplant import N_BASE, Kernels

__all__ = ["FmuError", "FmuPlant", "FmuInstances", "load_fmu", "STATE_FIELDS", "FMI_ERROR"]

#: the loop's plant state of an FMU vehicle
STATE_FIELDS = ("w1", "w2", "T_gear", "T_mot", "scratch", "t", "status", "flags")
(X_W1, X_W2, X_TG, X_TM, X_U, X_T, X_ST, X_FL) = range(len(STATE_FIELDS))
#: a status at or above this (fmi2Discard / fmi3Discard) stops the FMU's vehicle
FMI_ERROR = 2
_STATUS = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}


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
    param_fields: tuple[str, ...] = ("instance",)

    def __post_init__(self):
        self._vr = np.array(self.vr_inputs + self.vr_outputs, dtype=np.uint32)  # kept alive: its address is compiled in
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
    def functions(self) -> tuple:
        """(set, get, doStep): the FMU's ``fmi2SetReal``, ``fmi2GetReal``, ``fmi2DoStep`` (FMI
        2) or ``fmi3SetFloat64``, ``fmi3GetFloat64``, ``fmi3DoStep`` (FMI 3) as ctypes functions
        with their argument types (pointers as ``c_void_p``), callable from compiled code."""
        if self._lib is None:
            self.instantiate(1).free()
        lib = self._lib
        P, D, S = ctypes.c_void_p, ctypes.c_double, ctypes.c_size_t

        def fn(name, argtypes):
            f = getattr(lib, name)
            f.restype, f.argtypes = ctypes.c_int32, argtypes
            return f

        if self.fmi_version.startswith("2"):
            return fn("fmi2SetReal", (P, P, S, P)), fn("fmi2GetReal", (P, P, S, P)), fn("fmi2DoStep", (P, D, D, ctypes.c_int32))
        return (fn("fmi3SetFloat64", (P, P, S, P, S)), fn("fmi3GetFloat64", (P, P, S, P, S)),
                fn("fmi3DoStep", (P, D, D, ctypes.c_bool, P, P, P, P)))  # fmt: skip

    @functools.cached_property
    def kernels(self) -> Kernels:
        """``step``, ``outputs`` and ``recorded`` for the loop (:mod:`ocm.loop.kernel`)."""
        SET, GET, DOSTEP = self.functions
        if self.fmi_version.startswith("2"):
            step_call = "DOSTEP(inst, t, hs, 1)"
            set_call, get_call = "SET(inst, {vr}, 1, {val})", "GET(inst, {vr}, 1, {val})"
        else:
            step_call = "DOSTEP(inst, t, hs, True, fl, fl + 1, fl + 2, base + 8 * iu)"
            set_call, get_call = "SET(inst, {vr}, 1, {val}, 1)", "GET(inst, {vr}, 1, {val}, 1)"
        vr = self._vr.ctypes.data
        ins = [("Tref", 0)] + ([("Tl", 1)] if self.has_load else []) + ([("Tb", 2)] if self.has_brake else [])
        lines = []
        for k, (var, _) in enumerate(ins):
            lines.append(f"    X[iu] = {var}")
            lines.append(f"    st = max(st, {set_call.format(vr=vr + 4 * k, val='base + 8 * iu')})")
        n_in = len(ins)
        outs = [X_W1, X_W2, X_TG] + ([X_TM] if len(self.vr_outputs) == 4 else [])
        gets = "\n".join(f"    st = max(st, {get_call.format(vr=vr + 4 * (n_in + j), val=f'base + 8 * at(xb, {x}, W, i)')})"
                         for j, x in enumerate(outs))  # fmt: skip
        no_tm = "" if len(outs) == 4 else f"    X[at(xb, {X_TM}, W, i)] = Tref\n"
        src = f"""
def step(P, pb, X, xb, W, i, Tref, Tl, Tb, h):
    ist = at(xb, {X_ST}, W, i)
    if X[ist] >= {FMI_ERROR}:  # the FMU failed: it is not called again, its outputs are NaN
        for j in range({X_U}):
            X[at(xb, j, W, i)] = np.nan
        return
    inst = np.uint64(np.int64(P[at(pb, {N_BASE}, W, i)]))
    base = X.ctypes.data
    fl = {self._flags.ctypes.data}
    iu = at(xb, {X_U}, W, i)
    it = at(xb, {X_T}, W, i)
    st = 0
{chr(10).join(lines)}
    t = X[it]
    hs = h / {self.cfg.steps_per_tick}
    for s in range({self.cfg.steps_per_tick}):
        st = max(st, {step_call})
        if st >= {FMI_ERROR}:
            break
        t = t + hs
    X[it] = t
    if st < {FMI_ERROR}:
{chr(10).join("    " + g for g in gets.splitlines())}
{("    " + no_tm) if no_tm else ""}
    X[ist] = max(X[ist], float(st))


def outputs(P, pb, X, xb, W, i, Tl, Tb):
    # the load is what was fed to the FMU (an FMU without load inputs keeps its load to itself)
    return X[at(xb, {X_TG}, W, i)], {"Tl" if self.has_load else "0.0"} + {"Tb" if self.has_brake else "0.0"}, X[at(xb, {X_TM}, W, i)]


def recorded(X, xb, W, i):
    return np.nan, np.nan
"""
        ns = {"at": at, "np": np, "SET": SET, "GET": GET, "DOSTEP": DOSTEP}
        exec(compile(src, f"<sim.fmu kernels of {self.path.name}>", "exec"), ns)
        opts = dict(error_model="numpy", _nrt=False, no_cpython_wrapper=True)
        return Kernels(*(njit(**opts)(ns[f]) for f in ("step", "outputs", "recorded")))


class FmuInstances:
    """The FMU instances of one loop's vehicles: their addresses (for the parameter bank), a
    reset to the start (:meth:`initial_rows`) and the tick they are at."""

    def __init__(self, plant: FmuPlant, slaves: list):
        self.plant, self.slaves, self.k = plant, slaves, 0
        self.addresses = []
        for s in slaves:
            a = int(ctypes.cast(s.component, ctypes.c_void_p).value or 0)
            if a == 0 or float(a) != a or a >= 2**53:
                raise FmuError(f"{plant.path}: instance address {a:#x} cannot be held in the parameter bank")
            self.addresses.append(a)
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

