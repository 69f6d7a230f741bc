"""Digests of what must come out bit for bit the same on any compile target and after any process
history, for tests/ocm/test_determinism.py, which runs this in fresh processes (the host target,
``NUMBA_CPU_NAME=generic``, and after other vehicles) and compares the digests.

The promises that hold inside one process are asserted here: straight = chunked = continued and
batch = single for the compiled loop (a hand-made parameter set, so that no design is involved),
a life stopped at a commit and resumed = the life straight; (``--fleet``) a fleet on two dask
workers. Then the digests of each.

    python -m tests.ocm.determinism_probe OUT.json [--after-others] [--fleet] [--loop-only]

``--after-others``: first run other vehicles in this process (a small fleet on a dask worker,
whose nanny sets BLAS thread counts in this process's environment, and an experiment on another
plant), as a fleet worker or a long session would. ``--loop-only``: the compiled loop's digest
alone (no life).
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np


def _digest(chunks) -> str:
    h = hashlib.sha256()
    for c in chunks:
        h.update(np.ascontiguousarray(c).tobytes() if isinstance(c, np.ndarray) else c)
    return h.hexdigest()[:16]


def _hand_made_set():
    from controller.params import DampingController, Envelope, ObserverParams, ParameterSet

    return ParameterSet(
        id="probe", sample_time_s=0.001, provenance="tests/ocm/determinism_probe.py (hand-made, not a design)",
        observer=ObserverParams(J1_kgm2=0.1, J2_kgm2=0.35, stiffness_Nm_per_rad=523.0, backlash_half_width_rad=0.02,
                                delay_samples=7, L=((0.32, -0.03), (0.013, 0.016), (-0.036, 0.01))),
        controller=DampingController(num=(-8.0, 11.2, -3.6), den=(1.0, -2.3000000000000003, 1.7400000000000002,
                                                                     -0.43200000000000005)),
        envelope=Envelope(T_ctrl_max_Nm=50.0, rate_limit_Nm_per_s=2.0e4),
    )  # fmt: skip


def loop_digest() -> str:
    """The compiled loop, three vehicles with noisy CAN timing (jitter, frame loss), backlash."""
    from ocm import loop as lp
    from sim.config import DriveConfig, SensorConfig, StepsProfile, TimingConfig, UnevenPedal
    from tests.conftest import two_mass

    sensors = SensorConfig(w2_delay_samples=7, w2_quantisation_rad_s=0.25, w1_noise_rad_s=0.05, w2_noise_rad_s=0.1,
                           w2_jitter_samples=2, w2_frame_loss_probability=0.05, T_mot_lag_s=0.002)  # fmt: skip
    drive = DriveConfig(duration_s=2.0, uneven=UnevenPedal(std_Nm=2.0), seed=3,
                        driver=StepsProfile(points=[(0.0, 0.0), (0.3, 80.0), (1.0, -40.0), (1.6, 30.0)], ramp_s=0.03))  # fmt: skip
    plants = [two_mass(f, backlash_half_width_rad=0.02) for f in (7.0, 11.0, 4.0)]
    ps = _hand_made_set()
    rec = ("T_gear_Nm", "T_ctrl_Nm", "T_gear_hat_Nm", "w1_rad_s", "w2_meas_rad_s")
    loop = lp.make_closed_loop(plants, sensors, TimingConfig(), drive, ps, seed=5)
    whole = lp.simulate(loop, record=rec, chunk_ticks=1 << 20)
    chunked = lp.simulate(loop, record=rec, chunk_ticks=97)
    half = lp.simulate(loop, n=loop.n_ticks // 2, record=rec)
    rest = lp.simulate(loop, half.state, record=rec)
    for name in rec:
        assert np.array_equal(whole.signals[name], chunked.signals[name]), f"chunked != straight: {name}"
        assert np.array_equal(whole.signals[name], np.concatenate([half.signals[name], rest.signals[name]])), \
            f"continued != straight: {name}"  # fmt: skip
    for v, p in enumerate(plants):
        one = lp.simulate(lp.make_closed_loop(p, sensors, TimingConfig(), drive, ps, seed=5, vehicle_ids=[v]), record=rec)
        for name in rec:
            assert np.array_equal(whole.signals[name][:, v], one.signals[name][:, 0]), f"batch != single: {name}"
    return _digest(whole.signals[n] for n in rec)


def life_digest() -> str:
    """A short life (off, fixed, adaptive: designs, re-identification, switches), straight, and
    the same life stopped at its second epoch's checkpoint and resumed."""
    import ocm.jobs.life as life
    from tests.ocm.test_life import _files, tiny

    base = Path(tempfile.mkdtemp())
    life.run_life(tiny(epochs=2), base / "straight", figures=False)

    class Stop(Exception):
        pass

    def stop(epoch, phase):
        if epoch == 1 and phase == "checkpoint":
            raise Stop

    try:
        life.run_life(tiny(epochs=2), base / "stopped", figures=False, on_commit=stop)
    except Stop:
        pass
    life.run_life(None, base / "stopped", resume=True, figures=False)
    a, b = _files(base / "straight"), _files(base / "stopped")
    assert a == b, f"resumed != straight: {[k for k in a if a[k] != b.get(k)]}"
    return _digest(a[k] for k in sorted(a))


def _two_vehicle_fleet():
    """Two vehicles, one epoch, damping off: the compiled loop in the dask workers (for the
    generic target, built there). No design runs in the workers: a design in a fresh process
    costs 5 - 10 s per vehicle, and the design's bits across processes and workers are
    tests/ocm/test_fleet.py's (1 worker = 2, fixed mode) and this probe's life (in-process)."""
    from tests.ocm.test_fleet import _tiny_fleet

    fleet = _tiny_fleet()
    return fleet.model_copy(update={"monte_carlo": fleet.monte_carlo.model_copy(update={"vehicles": 2}),
                                    "aging": fleet.aging.model_copy(update={"epochs": 1, "modes": ["off"]})})  # fmt: skip


def fleet_digest() -> str:
    """A fleet of two vehicles on two dask workers, a vehicle each (the kernels built in the
    workers for the probe's target): the digest the test compares between targets. (One worker
    against two, the same bytes: tests/ocm/test_fleet.py.)"""
    from ocm.jobs.fleet import run_fleet

    base = Path(tempfile.mkdtemp())
    res = run_fleet(_two_vehicle_fleet(), base / "w2", workers=2, figures=False)
    files = {r.id: [p.read_bytes() for p in sorted((base / "w2" / "runs" / r.id / "epochs").glob("*.parquet"))]
             for r in res.runs}  # fmt: skip
    return _digest(b for k in sorted(files) for b in files[k])


def other_vehicles() -> None:
    """Vehicles before: a fleet of two on a dask worker, and an experiment on a 12 Hz plant."""
    import ocm
    from ocm.config import parse_config
    from ocm.jobs.fleet import run_fleet

    run_fleet(_two_vehicle_fleet(), Path(tempfile.mkdtemp()) / "fleet", workers=1, figures=False)
    ocm.run(parse_config({"plant": {"J1_kgm2": 0.2, "J2_kgm2": 0.3, "stiffness_Nm_per_rad": 680.0},
                          "ocm": {"mode": "fixed"}, "scenario": [{"name": "tip", "duration_s": 2.0}]}))  # fmt: skip


def main(argv: list[str]) -> None:
    if "--after-others" in argv:
        other_vehicles()
    out = {"loop": loop_digest()}
    if "--loop-only" not in argv:
        out["life"] = life_digest()
    if "--fleet" in argv:
        out["fleet"] = fleet_digest()
    Path(argv[0]).write_text(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1:])
