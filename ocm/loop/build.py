"""The closed loop as a recipe (:class:`ClosedLoop`) and its state (:class:`LoopState`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numba
import numpy as np

from controller.kernels import CTRL_FIELDS, CTRL_STATE_FIELDS, initial_controller_state
from controller.params import RT_FIELDS, ParameterSet, rt_record
from controller.rt import ring_length
from ocm.loop.layout import (BATCH_TILE, CONTROLLERS, F_FULL_LOAD, F_JITTER, F_NOISE, I_L, I_NRING, NP, NS,
                             OP_CTRL, OP_PLANT, OP_RT0, OP_RT1, OP_SENS, OS_CTRL, OS_PLANT, OS_SENS, PARAM_LAYOUT)  # fmt: skip
from sim.config import DriveConfig, PlantConfig, SensorConfig, TimingConfig
from sim.fields import MODELS, PLANT_FIELDS, STATE_FIELDS
from sim.layout import n_tiles, pack_lanes
from sim.plant import check_integration, plant_record
from sim.profiles import Drive, drive_has_brake, make_drive
from sim.sensors import SENSOR_FIELDS, SENSOR_STATE_FIELDS, initial_sensor_state, sensor_keys, sensor_record, sensor_timing
from sim.fmu import load_fmu
from sim.userplant import N_BASE, resolve

__all__ = ["ClosedLoop", "LoopState", "make_closed_loop", "initial_state", "as_list"]


@dataclass(frozen=True)
class ClosedLoop:
    """A composed closed loop of one or more vehicles: the recipe of a run (immutable).

    Build it with :func:`make_closed_loop`. ``P`` is the parameter bank (read only), ``ints``
    the structural integers shared by all vehicles.
    """

    n_lanes: int
    W: int
    model: int
    ctrl: int
    features: int
    P: np.ndarray
    ints: np.ndarray
    ts: float
    drive: Drive
    n_threads: int
    #: a user plant's :class:`sim.userplant.PlantModel` (model "user") or an FMU's
    #: :class:`sim.fmu.FmuPlant` (model "fmu"), else None
    plant_model: object = None
    #: the FMU instances of the vehicles (model "fmu", :class:`sim.fmu.FmuInstances`), else None
    fmu: object = None

    @property
    def n_ticks(self) -> int:
        """Ticks of the configured drive."""
        return self.drive.n_ticks

    @property
    def model_name(self) -> str:
        return next(m for m, c in MODELS.items() if c == self.model)

    @property
    def state_fields(self) -> tuple[str, ...]:
        """Names of the plant state of the loop's model."""
        return self.plant_model.state_fields if self.plant_model is not None else STATE_FIELDS[self.model_name]


@dataclass(frozen=True)
class LoopState:
    """State of a closed loop at tick ``k``: the state bank and the two delay lines."""

    k: int
    S: np.ndarray
    SR: np.ndarray
    CR: np.ndarray

    def copy(self) -> "LoopState":
        return LoopState(self.k, self.S.copy(), self.SR.copy(), self.CR.copy())


def as_list(x, n: int, name: str) -> list:
    if isinstance(x, (list, tuple)):
        if len(x) != n:
            raise ValueError(f"{name}: got {len(x)} entries for {n} vehicles")
        return list(x)
    return [x] * n


def make_closed_loop(
    plants: PlantConfig | Sequence[PlantConfig],
    sensors: SensorConfig,
    timing: TimingConfig,
    drive: DriveConfig,
    controller: ParameterSet | np.ndarray | Sequence[ParameterSet | np.ndarray] | None = None,
    *,
    observer_delay_samples: int | None = None,
    seed: int = 0,
    vehicle_ids: Sequence[int] | None = None,
    n_threads: int | None = None,
) -> ClosedLoop:
    """Compose plant(s), sensors, drive and a real-time step into a runnable closed loop.

    ``controller`` is a :class:`controller.params.ParameterSet` (the real-time layer of
    :mod:`controller.rt`), a record of :func:`controller.kernels.seed_record` (the seed's
    structure without envelope, as in the SPEC workload), one for all vehicles or one per
    vehicle, or None to run without control. ``observer_delay_samples``
    is the CAN delay the observer assumes (default: the sensors' delay). ``seed`` seeds the
    sensor noise: vehicle ``vehicle_ids[j]`` (default ``j``) gets that child of
    ``SeedSequence(seed)``, so a vehicle has the same noise alone and in any batch.
    """
    plants = list(plants) if isinstance(plants, (list, tuple)) else [plants]
    B = len(plants)
    if B < 1:
        raise ValueError("need at least one plant")
    models = {p.model for p in plants}
    if len(models) != 1:
        raise ValueError(f"all vehicles of a batch must use the same plant model, got {sorted(models)}")
    model_name = models.pop()
    model = MODELS[model_name]
    plant_model = fmu = None
    if model_name == "fmu":
        specs = {p.fmu.model_dump_json() for p in plants}
        if len(specs) != 1:
            raise ValueError("all vehicles of a batch must use the same FMU and [plant.fmu] section")
        plant_model = load_fmu(plants[0])
        fmu = plant_model.instantiate(B)
    elif model == MODELS["user"]:
        specs = {p.user.model for p in plants}
        if len(specs) != 1:
            raise ValueError(f"all vehicles of a batch must use the same user plant model, got {sorted(specs)}")
        plant_model = resolve(plants[0])
    else:  # a sampled or aged vehicle the config's check has not seen: never integrated unstably
        for j, p in enumerate(plants):
            check_integration(p, timing, f"vehicle {j}" if B > 1 else "[plant]", warn=False)
    W = 1 if B == 1 else BATCH_TILE
    ctrl_recs = as_list(controller, B, "controller") if controller is not None else [None] * B
    kinds = {type(c) for c in ctrl_recs}
    if controller is None:
        ctrl = CONTROLLERS["none"]
    elif kinds == {ParameterSet}:
        ctrl = CONTROLLERS["rt"]
        delays = {c.observer.delay_samples for c in ctrl_recs}
        if len(delays) != 1:
            raise ValueError(f"all parameter sets of a batch must assume the same CAN delay, got {sorted(delays)}")
        if observer_delay_samples is None:
            observer_delay_samples = delays.pop()
        elif delays != {observer_delay_samples}:
            raise ValueError(f"observer_delay_samples={observer_delay_samples} but the parameter sets assume {delays}")
        bad_ts = {c.sample_time_s for c in ctrl_recs} - {timing.sample_time_s}
        if bad_ts:
            raise ValueError(f"parameter sets are for sample time {bad_ts}, the loop runs {timing.sample_time_s} s")
    elif all(isinstance(c, np.ndarray) for c in ctrl_recs):
        ctrl = CONTROLLERS["seed"]
    else:
        raise ValueError("controller must be None, seed records (arrays) or ParameterSet objects, not a mix")
    ids = list(range(B)) if vehicle_ids is None else [int(v) for v in vehicle_ids]
    if len(ids) != B or min(ids) < 0:
        raise ValueError(f"vehicle_ids must be {B} integers >= 0, got {vehicle_ids}")
    keys = sensor_keys(seed, ids)
    rows = np.zeros((B, NP))
    for i, (p, c) in enumerate(zip(plants, ctrl_recs)):
        rows[i, PARAM_LAYOUT["plant"].offset : OP_PLANT + len(PLANT_FIELDS)] = plant_record(p, timing)
        rows[i, OP_SENS : OP_SENS + len(SENSOR_FIELDS)] = sensor_record(sensors, timing, keys[i])
        if fmu is not None:
            rec = plant_model.param_row(fmu.addresses[i])
            rows[i, OP_PLANT + N_BASE : OP_PLANT + N_BASE + len(rec)] = rec
        if isinstance(c, ParameterSet):
            rec = rt_record(c)
            rows[i, OP_RT0 : OP_RT0 + len(RT_FIELDS)] = rec
            rows[i, OP_RT1 : OP_RT1 + len(RT_FIELDS)] = rec
        elif c is not None:
            c = np.asarray(c, dtype=np.float64)
            if c.shape != (len(CTRL_FIELDS),):
                raise ValueError(f"controller record must have shape ({len(CTRL_FIELDS)},), got {c.shape}")
            rows[i, OP_CTRL : OP_CTRL + len(CTRL_FIELDS)] = c
    P = pack_lanes(rows, W)
    P.flags.writeable = False
    N, J, Pf, L, timeout = sensor_timing(sensors)
    nobs = N if observer_delay_samples is None else int(observer_delay_samples)
    if nobs < 0:
        raise ValueError(f"observer_delay_samples must be >= 0, got {nobs}")
    # the observers' delay rings: nobs past estimates, and J more for the real-time layer, which
    # compares a frame arriving late (CAN latency jitter) with the estimate of its age (read at
    # the ring's end, nobs, where the age is not known: every frame taken as nobs old)
    nring = ring_length(nobs, J if ctrl == CONTROLLERS["rt"] and sensors.w2_age_known else 0)
    # an FMU takes its steps per tick itself (sim.fmu): the loop calls it once a tick
    ints = np.array([N, J, Pf, L, timeout, nobs, 1 if fmu is not None else timing.rk4_substeps, nring], dtype=np.int64)
    ints.flags.writeable = False
    threads = n_threads or numba.get_num_threads()
    drv = make_drive(drive, timing.sample_time_s)
    pl = PARAM_LAYOUT["plant"]
    nonlinear = rows[:, [pl.index("c2"), pl.index("cc2")]].any() or drive_has_brake(drv)
    sl = PARAM_LAYOUT["sensors"]
    noisy = rows[:, [sl.index(f) for f in ("sd_w1", "sd_w2", "sd_tl", "p_loss")]].any()
    features = (
        (F_JITTER if J > 0 else 0)
        | (F_FULL_LOAD if nonlinear or model != MODELS["two_mass"] else 0)
        | (F_NOISE if noisy else 0)
    )
    return ClosedLoop(
        n_lanes=B,
        W=W,
        model=model,
        ctrl=ctrl,
        features=features,
        P=P,
        ints=ints,
        ts=timing.sample_time_s,
        drive=drv,
        n_threads=max(1, min(threads, n_tiles(B, W))),
        plant_model=plant_model,
        fmu=fmu,
    )


def initial_state(loop: ClosedLoop, plant_state: np.ndarray | None = None) -> LoopState:
    """State at tick 0: empty delay lines, observer and controller at 0, the plants at rest or at
    ``plant_state`` (shape (n_state,) for all vehicles or (n_vehicles, n_state); fields
    :attr:`ClosedLoop.state_fields`, see also :func:`sim.plant.initial_plant_state`)."""
    B = loop.n_lanes
    n_x = len(loop.state_fields)
    rows = np.zeros((B, NS))
    if loop.fmu is not None:  # the FMUs reset and initialised: their outputs at t = 0
        if plant_state is not None:
            raise ValueError("an FMU plant starts as the FMU initialises; plant_state cannot be given")
        rows[:, OS_PLANT : OS_PLANT + n_x] = loop.fmu.initial_rows()
    if plant_state is not None:
        x = np.asarray(plant_state, dtype=np.float64)
        if x.shape not in ((n_x,), (B, n_x)):
            raise ValueError(f"plant_state must have shape ({n_x},) or ({B}, {n_x}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("plant_state must be finite")
        rows[:, OS_PLANT : OS_PLANT + n_x] = x
    rows[:, OS_SENS : OS_SENS + len(SENSOR_STATE_FIELDS)] = initial_sensor_state()
    rows[:, OS_CTRL : OS_CTRL + len(CTRL_STATE_FIELDS)] = initial_controller_state()
    S = pack_lanes(rows, loop.W)
    T = n_tiles(B, loop.W)
    SR = np.zeros(T * int(loop.ints[I_L]) * loop.W)
    CR = np.zeros(T * 2 * int(loop.ints[I_NRING]) * loop.W)
    return LoopState(0, S, SR, CR)
