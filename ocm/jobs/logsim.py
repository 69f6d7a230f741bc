"""Vehicle logs of simulated drives: the test material of the log import (``ocm import``).

A drive of the simulator (damping off, as a test vehicle records it) is sent as the CAN frames
of a DBC (:data:`EV_DBC`, an EV's inverter, torque-request and ABS/ESP messages): each message
every ``period_s`` from its own phase, its signals sampled at the frame's send tick, encoded
with cantools (the DBC's scaling and resolution), received ``delay_s`` plus a random jitter of
0 to ``jitter_s`` later, some frames lost, all frames gone during a bus-off gap; timestamps from
the Unix epoch as loggers write them. The frames are written with python-can's writers
(:func:`write_log`: BLF, ASC, candump ``.log``, TRC, MF4 by suffix).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ocm import loop as lp

__all__ = ["EV_DBC", "MessageTiming", "LogSpec", "simulated_truth", "log_messages", "write_log", "LOG_SUFFIXES"]

#: the example EV's DBC (inverter status and wheel speeds as an ABS/ESP sends them)
EV_DBC = Path(__file__).resolve().parents[2] / "examples" / "vehicle_log" / "ev.dbc"

#: the log formats python-can writes and reads here (MF4 through asammdf)
LOG_SUFFIXES = (".blf", ".asc", ".log", ".trc", ".mf4")


@dataclass(frozen=True)
class MessageTiming:
    """A message's send period, first send time, transport delay to the logger, receive jitter
    (uniform 0 .. ``jitter_s``) and frame loss probability."""

    period_s: float
    phase_s: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0


@dataclass(frozen=True)
class LogSpec:
    """The bus as logged: the timing of each message by name, a bus-off gap (no frames from
    ``bus_off_s[0]`` for ``bus_off_s[1]`` seconds; None: none), the referral of the wheel
    speeds (wheel radius, gear ratio) and the epoch time of the drive's tick 0."""

    messages: dict[str, MessageTiming] = field(default_factory=lambda: {
        "INV_Status": MessageTiming(0.01, 0.0, 0.0005, 0.0003),
        "VCU_TorqueRequest": MessageTiming(0.01, 0.003, 0.0005, 0.0003),
        "ESP_WheelSpeeds": MessageTiming(0.02, 0.007, 0.005, 0.002, 0.01),
    })  # fmt: skip
    bus_off_s: tuple[float, float] | None = None
    wheel_radius_m: float = 0.3
    gear_ratio: float = 9.0
    epoch_s: float = 1.7655e9


def simulated_truth(cfg, scenario: int = 0, seed: int = 0) -> dict[str, np.ndarray]:
    """The drive ``cfg.scenario[scenario]`` on ``cfg``'s plant without damping: per tick the
    true motor speed ``w1``, motor-referred wheel speed ``w2`` (rad/s), the T_mot estimate and
    T_ref (Nm), and the tick ``ts``."""
    loop = lp.make_closed_loop(cfg.plant, cfg.sensors, cfg.timing, cfg.scenario[scenario], None, seed=seed)
    res = lp.simulate(loop, record=("w1_rad_s", "w2_rad_s", "T_mot_est_Nm", "T_ref_Nm"))
    s = {k: v[:, 0] for k, v in res.signals.items()}
    return {"ts": np.float64(cfg.timing.sample_time_s), "w1": s["w1_rad_s"], "w2": s["w2_rad_s"],
            "T_mot": s["T_mot_est_Nm"], "T_ref": s["T_ref_Nm"]}  # fmt: skip


def _values(name: str, truth: dict, k: np.ndarray, spec: LogSpec) -> dict[str, np.ndarray]:
    """The signals of message ``name`` at the send ticks ``k`` (physical values)."""
    rpm = 60.0 / (2.0 * math.pi)
    kmh = 3.6 * spec.wheel_radius_m / spec.gear_ratio  # motor-referred rad/s -> wheel km/h
    if name == "INV_Status":
        return {"INV_MotorSpeed": truth["w1"][k] * rpm, "INV_TorqueActual": truth["T_mot"][k],
                "INV_DcCurrent": truth["T_mot"][k] * np.abs(truth["w1"][k]) / 350.0}  # fmt: skip
    if name == "VCU_TorqueRequest":
        return {"VCU_TorqueRequest": truth["T_ref"][k]}
    if name == "ESP_WheelSpeeds":
        v = np.abs(truth["w2"][k]) * kmh  # wheel speed sensors read the magnitude
        return {"ESP_WheelSpeed_FL": v, "ESP_WheelSpeed_FR": v, "ESP_WheelSpeed_RL": v, "ESP_WheelSpeed_RR": v}
    raise KeyError(f"no simulated signals for message {name!r}")


def log_messages(truth: dict, spec: LogSpec = LogSpec(), dbc: Path = EV_DBC, seed: int = 0) -> list:
    """The frames of the drive ``truth`` (:func:`simulated_truth`) as python-can messages in
    order of their receive timestamps."""
    import can
    import cantools

    db = cantools.database.load_file(str(dbc))
    rng = np.random.default_rng(seed)
    ts = float(truth["ts"])
    n = truth["w1"].size
    frames = []
    for name, tm in spec.messages.items():
        msg = db.get_message_by_name(name)
        t_send = np.arange(tm.phase_s, (n - 1) * ts, tm.period_s)
        k = np.minimum(np.floor(t_send / ts + 1e-9).astype(np.int64), n - 1)
        vals = _values(name, truth, k, spec)
        counter = next((s.name for s in msg.signals if s.name.endswith("AliveCounter")), None)
        t_rx = t_send + tm.delay_s + rng.uniform(0.0, tm.jitter_s, t_send.size)
        keep = rng.random(t_send.size) >= tm.loss
        if spec.bus_off_s is not None:
            a, d = spec.bus_off_s
            keep &= (t_rx < a) | (t_rx >= a + d)
        for j in np.flatnonzero(keep):
            sig = {s: float(np.clip(v[j], msg.get_signal_by_name(s).minimum, msg.get_signal_by_name(s).maximum))
                   for s, v in vals.items()}  # fmt: skip
            if counter:
                sig[counter] = int(j % 16)  # the sender counts every frame, the lost ones too
            data = msg.encode(sig, scaling=True, strict=False)
            frames.append(can.Message(timestamp=spec.epoch_s + float(t_rx[j]), arbitration_id=msg.frame_id,
                                      is_extended_id=msg.is_extended_frame, data=data, channel=0))  # fmt: skip
    frames.sort(key=lambda m: m.timestamp)
    return frames


def write_log(frames: list, path: Path) -> Path:
    """Write ``frames`` with python-can's writer for ``path``'s suffix (:data:`LOG_SUFFIXES`)."""
    import can

    path = Path(path)
    if path.suffix.lower() not in LOG_SUFFIXES:
        raise ValueError(f"{path}: the log format must be one of {LOG_SUFFIXES}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with can.Logger(str(path)) as writer:
        for m in frames:
            writer.on_message_received(m)
    return path


def main(argv=None) -> None:
    """``python -m ocm.jobs.logsim CONFIG --out LOG [--scenario NAME]``: a CAN log of one of the
    config's scenarios (default the first; damping off) on its ``[plant]``, in the format of
    LOG's suffix."""
    import argparse

    from ocm.config import load_config

    ap = argparse.ArgumentParser(prog="python -m ocm.jobs.logsim", description=main.__doc__)
    ap.add_argument("config")
    ap.add_argument("--out", required=True)
    ap.add_argument("--wheel-period-ms", type=float, default=20.0)
    ap.add_argument("--inverter-period-ms", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenario", default=None)
    a = ap.parse_args(argv)
    cfg = load_config(a.config)
    names = [s.name for s in cfg.scenario]
    if a.scenario is not None and a.scenario not in names:
        ap.error(f"--scenario {a.scenario!r}: the config's scenarios are {names}")
    which = names.index(a.scenario) if a.scenario else 0
    d = LogSpec().messages
    spec = LogSpec(messages={
        "INV_Status": MessageTiming(a.inverter_period_ms / 1e3, 0.0, d["INV_Status"].delay_s, d["INV_Status"].jitter_s),
        "VCU_TorqueRequest": MessageTiming(a.inverter_period_ms / 1e3, 0.003, 0.0005, 0.0003),
        "ESP_WheelSpeeds": MessageTiming(a.wheel_period_ms / 1e3, 0.007, 0.005, 0.002, 0.01),
    }, bus_off_s=(8.0, 0.3))  # fmt: skip
    frames = log_messages(simulated_truth(cfg, which, seed=a.seed), spec, seed=a.seed)
    print(write_log(frames, Path(a.out)), len(frames), "frames")


if __name__ == "__main__":  # pragma: no cover
    main()
