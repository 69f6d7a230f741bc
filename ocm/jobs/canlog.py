"""``ocm import``: a vehicle's CAN log and its DBC in, the record ``ocm identify`` and
``ocm replay`` read out.

Logs are read with python-can (Vector BLF and ASC, SocketCAN ``candump -L`` ``.log``, PEAK TRC)
and decoded with cantools; an ASAM MDF4 file with bus logging is decoded whole by asammdf's
``extract_bus_logging``. The *signal map* (TOML, :class:`SignalMap`) says which decoded signal
is the motor speed (w1), the T_mot estimate, the torque request (optional) and which wheel
speeds make w2 (their mean), their units and the referral to the motor side.

The record is on the tick ``tick_s`` from the first mapped frame: each signal is held from the
first tick at or after its frame's receive time; ``<x>_frame`` is 1 at the ticks where a new
frame of it arrived; ``w2_valid`` is 1 while the wheel-speed frames keep coming (no gap longer
than ``timeout_periods`` frame periods); w1 and T_mot are NaN in such a gap (a bus-off, a lost
logger buffer), which identification leaves out. A frame whose alive counter repeats the last
one is stale (its value is not taken), a jump of the counter counts the frames lost.

Per signal the import measures the frame period (median), the jitter (standard deviation of
the receive intervals), the lost and stale frames, the gaps and the resolution (the DBC scale in
the record's units); they are written into the record's Parquet metadata and beside it as
``<record>.json``, and printed as a table. For the wheel speed it also measures how late each
frame came against its sender's schedule (:func:`frame_lateness`): ``w2_late_samples``, at
the ticks a frame arrived, is how many ticks later it was taken than a frame on time (with the
least latency, the transport delay the config's CAN delay stands for, which no log can show),
so that ``ocm replay`` compares a late frame with the estimate of its age, as the real-time
layer does with a time-stamped frame, and ``ocm identify`` compares it with the model's speed
at the tick it was sampled.

Every bad input raises :class:`LogImportError` naming the file, the line or frame, the message
or the signal; nothing is written then.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from ocm.store.tables import write_table

__all__ = ["LogImportError", "SignalRef", "WheelSpeedRef", "Referral", "SignalMap", "load_signal_map",
           "read_frames", "import_log", "ImportResult", "timing_table", "SPEED_UNITS", "TORQUE_UNITS",
           "IMPORT_FORMAT", "FRAME_COLUMNS", "write_import", "decode_columns", "frame_lateness",
           "LATENESS_WINDOW_FRAMES"]  # fmt: skip

IMPORT_FORMAT = "ocm-import/1"

#: rad/s per unit of a rotational speed (the motor's, or the wheel's before the referral)
SPEED_UNITS = {"rad/s": 1.0, "rpm": 2.0 * math.pi / 60.0, "1/min": 2.0 * math.pi / 60.0, "deg/s": math.pi / 180.0}
#: m/s per unit of a wheel's circumferential speed (divided by the wheel radius)
LINEAR_UNITS = {"km/h": 1.0 / 3.6, "m/s": 1.0, "mph": 0.44704}
#: Nm per unit of torque
TORQUE_UNITS = {"Nm": 1.0, "N.m": 1.0, "N*m": 1.0, "kNm": 1000.0}

#: the record's signal columns and their frame-arrival flags
FRAME_COLUMNS = {"w1_rad_s": "w1_frame", "T_mot_Nm": "T_mot_frame", "T_ref_Nm": "T_ref_frame", "w2_rad_s": "w2_frame"}

#: the readers of python-can by suffix (MF4 goes through asammdf)
_READERS = {".blf": "BLFReader", ".asc": "ASCReader", ".log": "CanutilsLogReader", ".trc": "TRCReader"}


class LogImportError(ValueError):
    """A log, DBC or signal map that cannot be imported; the message names what is wrong."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    @field_validator("factor", check_fields=False)
    @classmethod
    def _nonzero(cls, v):
        if not (math.isfinite(v) and v != 0.0):
            raise ValueError("the factor must be finite and not 0")
        return v


class SignalRef(_Model):
    """A DBC signal (``Signal`` or ``Message.Signal``), its unit (default: the DBC's) and a
    factor applied after the unit (e.g. -1 for a sign)."""

    signal: str = Field(min_length=1)
    unit: str | None = None
    factor: float = 1.0


class WheelSpeedRef(_Model):
    """The wheel speeds whose mean is w2 (all in one message), their unit (a rotational one,
    or km/h, m/s, mph with ``[referral] wheel_radius_m``) and a factor."""

    signals: list[str] = Field(min_length=1)
    unit: str | None = None
    factor: float = 1.0


class Referral(_Model):
    """Wheel speed to motor side: w2 = wheel angular speed * gear_ratio."""

    gear_ratio: float = Field(gt=0.0, le=1000.0)
    wheel_radius_m: float | None = Field(None, gt=0.0, le=10.0)


class SignalMap(_Model):
    """Which decoded signals make the record (see the module's doc)."""

    tick_s: float = Field(0.001, gt=0.0, le=1.0)
    timeout_periods: float = Field(3.0, ge=1.5, le=1000.0)
    alive_counters: bool = True
    motor_speed: SignalRef
    motor_torque: SignalRef
    torque_request: SignalRef | None = None
    wheel_speed: WheelSpeedRef
    referral: Referral


def load_signal_map(path: Path) -> SignalMap:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise LogImportError(f"{path}: cannot read the signal map ({e.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise LogImportError(f"{path}: the signal map is not valid TOML: {e}") from None
    try:
        return SignalMap.model_validate(data)
    except ValidationError as e:
        lines = []
        for err in e.errors():
            loc = ".".join(str(p) for p in err["loc"]) or "(root)"
            if err["type"] == "extra_forbidden":
                lines.append(f"{loc}: unknown key")
            elif err["type"] == "missing":
                lines.append(f"{loc}: missing")
            else:
                lines.append(f"{loc} = {err.get('input')!r}: {err['msg']}")
        raise LogImportError(f"{path}: " + "; ".join(lines)) from None


# --- reading frames ----------------------------------------------------------------------------


@dataclass
class Frames:
    """The frames of one CAN id: receive timestamps (s, as logged) and payloads (n, dlc)."""

    t: np.ndarray
    data: np.ndarray


def _dbc(path: Path):
    import cantools

    path = Path(path)
    if not path.is_file():
        raise LogImportError(f"{path}: no such DBC file")
    try:
        return cantools.database.load_file(str(path), database_format="dbc")
    except Exception as e:  # cantools raises its own errors, and others from the parser
        raise LogImportError(f"{path}: not a valid DBC file: {e}") from None


def read_frames(log: Path, ids: set[int]) -> dict[int, Frames]:
    """The frames of the CAN ids ``ids`` in ``log`` (python-can's reader for its suffix), with
    checks: the file is of its format, the timestamps never go backwards."""
    import can

    log = Path(log)
    suffix = log.suffix.lower()
    if suffix not in _READERS:
        raise LogImportError(f"{log}: unknown log format {suffix!r}; use one of {sorted(_READERS) + ['.mf4']}")
    if not log.is_file():
        raise LogImportError(f"{log}: no such log file")
    kw = {"relative_timestamp": False} if suffix == ".asc" else {}
    ts: dict[int, list] = {i: [] for i in ids}
    data: dict[int, list] = {i: [] for i in ids}
    last = -math.inf
    n = 0
    try:
        with getattr(can, _READERS[suffix])(str(log), **kw) as reader:
            for n, msg in enumerate(reader, 1):
                if msg.timestamp < last - 1e-9:
                    raise LogImportError(f"{log}: frame {n} (id 0x{msg.arbitration_id:X}) has the timestamp "
                                         f"{msg.timestamp:.6f} s, before the frame ahead of it ({last:.6f} s): "
                                         "the log's time goes backwards")  # fmt: skip
                last = max(last, msg.timestamp)
                if msg.is_error_frame or msg.is_remote_frame or msg.arbitration_id not in ts:
                    continue
                ts[msg.arbitration_id].append(msg.timestamp)
                data[msg.arbitration_id].append(bytes(msg.data))
    except LogImportError:
        raise
    except Exception as e:  # the readers raise many kinds on a file that is not of their format
        raise LogImportError(f"{log}: not a readable {suffix[1:].upper()} log (after {n} frames): "
                             f"{type(e).__name__}: {e}") from None  # fmt: skip
    if n == 0:
        raise LogImportError(f"{log}: no CAN frames in the file (is it a {suffix[1:].upper()} log?)")
    _check_complete(log, suffix)
    out = {}
    for i in ids:
        rows = data[i]
        width = max((len(d) for d in rows), default=0)
        if rows and all(len(d) == width for d in rows):  # one DLC: the payloads as one block
            arr = np.frombuffer(b"".join(rows), dtype=np.uint8).reshape(len(rows), width).copy()
        else:
            arr = np.zeros((len(rows), max(width, 1)), dtype=np.uint8)
            for j, d in enumerate(rows):
                arr[j, : len(d)] = np.frombuffer(d, dtype=np.uint8)
        out[i] = Frames(np.asarray(ts[i], dtype=np.float64), arr)
    return out


def _check_complete(log: Path, suffix: str) -> None:
    """A BLF shorter than its header says, an ASC without its closing line: truncated (the
    readers stop quietly at the last whole frame)."""
    import can

    if suffix == ".blf":
        with can.BLFReader(str(log)) as r:
            size = r.file_size
        if log.stat().st_size < size:
            raise LogImportError(f"{log}: truncated: {log.stat().st_size} of the {size} bytes its header gives")
    elif suffix == ".asc":
        with open(log, "rb") as f:
            f.seek(max(0, log.stat().st_size - 4096))
            if b"End TriggerBlock" not in f.read():
                raise LogImportError(f"{log}: truncated: the ASC log does not end with 'End TriggerBlock'")


def _decode(msg, fr: Frames, names: list[str]) -> dict[str, np.ndarray]:
    """Physical values of ``names`` in every frame of ``msg``: :func:`decode_columns` where the
    signals are plain integers in up to 8 bytes, else cantools frame by frame."""
    plain = (msg.length <= 8 and not msg.is_multiplexed()
             and all(not s.is_float and s.length <= 63 for s in msg.signals if s.name in names))  # fmt: skip
    if plain and fr.data.shape[0]:
        return decode_columns(msg, fr.data, names)
    out = {s: np.empty(fr.t.size) for s in names}
    for j, row in enumerate(fr.data):
        try:
            d = msg.decode(bytes(row[: msg.length]), decode_choices=False, allow_truncated=True)
        except Exception as e:
            raise LogImportError(f"frame {j} of {msg.name} (id 0x{msg.frame_id:X}) at {fr.t[j]:.6f} s cannot be "
                                 f"decoded: {e}") from None  # fmt: skip
        for s in names:
            out[s][j] = d.get(s, math.nan)
    return out


def decode_columns(msg, data: np.ndarray, names: list[str]) -> dict[str, np.ndarray]:
    """The DBC's integer signals of all frames at once, from the signal definitions cantools
    parsed (start bit, length, byte order, sign, scale, offset): cantools decodes one frame per
    call, about 8 us, which is 9 s of an hour's log at 300 frames a second; this is 0.1 s.
    (Equal to cantools on every frame: tests/ocm/test_vehicle_log.py.)"""
    if data.shape[1] < msg.length:
        raise LogImportError(f"{msg.name} (id 0x{msg.frame_id:X}): frames of {data.shape[1]} bytes, the DBC gives {msg.length}")
    d = np.zeros((data.shape[0], 8), dtype=np.uint64)
    w = min(8, data.shape[1])
    d[:, :w] = data[:, :w]
    shifts = np.arange(8, dtype=np.uint64) * np.uint64(8)
    little = np.bitwise_or.reduce(d << shifts, axis=1)
    big = np.bitwise_or.reduce(d << shifts[::-1], axis=1)
    out = {}
    for sig in msg.signals:
        if sig.name not in names:
            continue
        n = sig.length
        mask = np.uint64((1 << n) - 1)
        if sig.byte_order == "little_endian":
            raw = (little >> np.uint64(sig.start)) & mask
        else:  # Motorola: the start bit is the MSB, counted in the DBC's sawtooth order
            msb = 8 * (sig.start // 8) + (7 - sig.start % 8)
            raw = (big >> np.uint64(64 - msb - n)) & mask
        val = raw.astype(np.int64)
        if sig.is_signed:
            val = np.where(val >= (1 << (n - 1)), val - (1 << n), val)
        out[sig.name] = val * float(sig.scale) + float(sig.offset)
    return out


def _read_mdf(log: Path, db_path: Path, wanted: dict[str, list[str]]) -> tuple[dict[str, np.ndarray], dict]:
    """asammdf's bus-logging decode of an MF4: per message name the receive times (absolute,
    from the file's start time) and the decoded signals."""
    from asammdf import MDF

    log = Path(log)
    if not log.is_file():
        raise LogImportError(f"{log}: no such log file")
    try:
        mdf = MDF(str(log))
    except Exception as e:
        raise LogImportError(f"{log}: not a readable MF4 file: {type(e).__name__}: {e}") from None
    with mdf:
        start = mdf.header.start_time.timestamp()
        try:
            dec = mdf.extract_bus_logging({"CAN": [(str(db_path), 0)]}, ignore_value2text_conversion=True)
        except Exception as e:
            raise LogImportError(f"{log}: its bus logging cannot be decoded with {db_path}: {e}") from None
        times, values = {}, {}
        with dec:
            for msg_name, sigs in wanted.items():
                for s in sigs:
                    # a signal name can repeat across messages (counters, checksums): the group
                    # asammdf made for this message is the one its comment names
                    hits = dec.whereis(s)
                    if len(hits) > 1:
                        hits = tuple(h for h in hits if f" message {msg_name} " in
                                     (dec.groups[h[0]].channel_group.comment or ""))  # fmt: skip
                    if not hits:
                        continue  # the message is not in the log: reported by the caller
                    if len(hits) > 1:
                        raise LogImportError(f"{log}: signal {s} of message {msg_name} is in {len(hits)} groups of the "
                                             "decoded log (several CAN channels?); one channel per import")  # fmt: skip
                    sig = dec.get(s, group=hits[0][0], index=hits[0][1], raw=False)
                    t = np.asarray(sig.timestamps, dtype=np.float64) + start
                    if msg_name not in times or t.size > times[msg_name].size:
                        times[msg_name] = t
                    values[(msg_name, s)] = np.asarray(sig.samples, dtype=np.float64)
    return times, values


# --- the import --------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImportResult:
    columns: dict[str, np.ndarray]
    metadata: dict


def _find_signal(db, ref: str, role: str):
    """(message, signal) of ``ref`` (``Signal`` or ``Message.Signal``) in the DBC."""
    msg_name, _, sig_name = ref.rpartition(".")
    if msg_name:
        try:
            msg = db.get_message_by_name(msg_name)
        except KeyError:
            raise LogImportError(f"{role}: the DBC has no message {msg_name!r}") from None
        if sig_name not in [s.name for s in msg.signals]:
            raise LogImportError(f"{role}: message {msg_name} has no signal {sig_name!r}; it has "
                                 f"{[s.name for s in msg.signals]}")  # fmt: skip
        return msg, msg.get_signal_by_name(sig_name)
    hits = [(m, s) for m in db.messages for s in m.signals if s.name == ref]
    if not hits:
        raise LogImportError(f"{role}: the DBC has no signal {ref!r}")
    if len(hits) > 1:
        raise LogImportError(f"{role}: signal {ref!r} is in several messages ({[m.name for m, _ in hits]}); "
                             "write Message.Signal")  # fmt: skip
    return hits[0]


#: other spellings of the units above, as DBC files write them (keys lower case, no spaces)
UNIT_SPELLINGS = {"u/min": "rpm", "rev/min": "rpm", "r/min": "rpm", "rpm": "rpm", "1/min": "1/min", "min^-1": "rpm",
                  "min-1": "rpm", "rad/s": "rad/s", "rad/sec": "rad/s", "deg/s": "deg/s", "deg/sec": "deg/s",
                  "\u00b0/s": "deg/s", "km/h": "km/h", "kmh": "km/h", "kph": "km/h", "m/s": "m/s", "mph": "mph",
                  "nm": "Nm", "n.m": "Nm", "n*m": "Nm", "n\u00b7m": "Nm", "knm": "kNm"}  # fmt: skip


def _canonical_unit(u: str) -> str:
    """``u`` as the unit tables spell it where it is one of UNIT_SPELLINGS (case and spaces
    aside: "U/min", "RPM", "Km/h ", "N m"), else as given."""
    return UNIT_SPELLINGS.get("".join(u.split()).lower(), u)


def _unit_factor(role: str, unit: str | None, dbc_unit: str | None, kind: str, referral: Referral) -> tuple[float, str]:
    given = unit if unit is not None else (dbc_unit or None)
    if given is None:
        raise LogImportError(f"{role}: the DBC gives no unit for the signal; set {role}.unit")
    u = _canonical_unit(given)
    if kind == "torque":
        if u not in TORQUE_UNITS:
            raise LogImportError(f"{role}: unknown torque unit {given!r}; use one of {sorted(TORQUE_UNITS)}")
        return TORQUE_UNITS[u], u
    if u in SPEED_UNITS:
        f = SPEED_UNITS[u]
    elif kind == "wheel" and u in LINEAR_UNITS:
        if referral.wheel_radius_m is None:
            raise LogImportError(f"{role}: a wheel speed in {u} needs referral.wheel_radius_m")
        f = LINEAR_UNITS[u] / referral.wheel_radius_m
    else:
        allowed = sorted(SPEED_UNITS) + (sorted(LINEAR_UNITS) if kind == "wheel" else [])
        raise LogImportError(f"{role}: unknown speed unit {given!r}; use one of {allowed}")
    return f * (referral.gear_ratio if kind == "wheel" else 1.0), u


def _counter_of(msg):
    names = [s for s in msg.signals if "alive" in s.name.lower() or s.name.lower().endswith("counter")]
    return names[0] if len(names) == 1 else None


def _timing(t: np.ndarray, counter: np.ndarray | None, counter_len: int, timeout_periods: float) -> dict:
    """Frame timing of one message: period, jitter, gaps, lost and stale frames; and per frame
    whether it is fresh (not a repeat of the alive counter)."""
    dt = np.diff(t)
    period = float(np.median(dt)) if dt.size else math.nan
    fresh = np.ones(t.size, dtype=bool)
    # frames lost in each interval: from the time it spans, and from the alive counter's jump
    # (which wraps after 2^bits frames, so a long gap is counted from the time)
    lost = np.maximum(np.round(dt / period) - 1.0, 0.0) if dt.size else np.zeros(0)
    if counter is not None and t.size > 1:
        step = np.mod(np.diff(counter.astype(np.int64)), 1 << counter_len)
        fresh[1:] = (step != 0) | (dt > 1.5 * period)  # a repeat after a long gap is a wrap
        lost = np.maximum(lost, np.where(step > 1, step - 1, 0))
    long = np.flatnonzero(dt > timeout_periods * period) if dt.size else np.zeros(0, int)
    return {"frames": int(t.size), "period_s": period,
            "jitter_s": float(np.std(dt[dt < 1.5 * period] - period)) if dt.size else math.nan,
            "lost": int(np.sum(lost)), "stale": int(np.sum(~fresh)),
            "gaps": [[float(t[i] - t[0]), float(dt[i])] for i in long[:100]], "fresh": fresh}  # fmt: skip


#: frames each side of a frame over which the sender's schedule is taken as the earliest arrival
LATENESS_WINDOW_FRAMES = 50


def frame_lateness(t: np.ndarray, window_frames: int = LATENESS_WINDOW_FRAMES) -> tuple[np.ndarray | None, dict]:
    """How late each frame of a periodic message arrived against its sender's schedule, in
    seconds (>= 0): (per frame, or None where the timing is not a periodic schedule; a summary
    with the reason).

    A periodic sender (an ABS/ESP sends its wheel speeds every 10 - 20 ms by its own clock)
    puts frame j on the bus at ``a + P j``; arbitration, gateways and the logger add a latency
    that varies from frame to frame (the jitter) on top of the least one (the transport delay,
    which a log cannot show). Each frame's slot j is its receive time over the median interval
    (lost frames leave their slots empty), the schedule a line fitted through the receive times
    of the slots, and the lateness each frame's distance above the earliest arrival within
    ``window_frames`` frames each side (the lower envelope: the frames that met the least
    latency; it follows a drift of the sender's clock against the logger's). A timing whose
    frames do not keep one slot each (an interval under half the period: event-triggered
    frames, or a jitter of more than half the period) has no schedule to measure against."""
    t = np.asarray(t, dtype=np.float64)
    if t.size < 3 * window_frames // 2 or t.size < 20:
        return None, {"estimated": False, "reason": f"{t.size} frames: too few to find the sender's schedule"}
    period = float(np.median(np.diff(t)))
    if not period > 0.0:
        return None, {"estimated": False, "reason": "frames with the same receive time: no schedule"}
    # slots from frame to frame (a lost frame leaves one empty; the median's error does not add up)
    steps = np.round(np.diff(t) / period)
    if np.any(steps < 1):
        return None, {"estimated": False, "reason": f"two frames within half a period ({1e3 * period:.3g} ms) of each "
                                                    "other: not a periodic schedule (event-triggered frames, or a "
                                                    "jitter of more than half the period)"}  # fmt: skip
    j = np.concatenate([[0.0], np.cumsum(steps)])
    a, P = np.polynomial.polynomial.polyfit(j, t, 1)  # the sender's period by its clock, as the logger's reads it
    from scipy.ndimage import minimum_filter1d

    r = t - (a + P * j)
    late = r - minimum_filter1d(r, size=2 * window_frames + 1, mode="nearest")
    return late, {"estimated": True, "sender_period_s": float(P), "window_frames": int(window_frames),
                  "lateness_p50_s": float(np.median(late)), "lateness_p95_s": float(np.quantile(late, 0.95)),
                  "lateness_max_s": float(late.max())}  # fmt: skip


def _lateness_ticks(t_rel: np.ndarray, late_s: np.ndarray, n: int, ts: float) -> np.ndarray:
    """Per tick: at a tick a (fresh) frame arrived at ``t_rel`` (the newest, as :func:`_hold`
    takes it), how many ticks later it was taken than it would have been on time (with the least
    latency: the transport delay the config's CAN delay stands for); NaN elsewhere. A whole
    number >= 0: the real-time layer's frame age is the CAN delay plus it (0 for every frame of a
    log without jitter, which then reads as it did without)."""
    k = np.ceil(t_rel / ts - 1e-9).astype(np.int64)
    extra = (k - np.ceil((t_rel - late_s) / ts - 1e-9)).astype(np.float64)
    inside = k < n
    out = np.full(n, np.nan)
    out[k[inside]] = extra[inside]  # (frames arriving in one tick: the last, the newest, stays)
    return out


def _hold(t_rel: np.ndarray, values: np.ndarray, fresh: np.ndarray, n: int, ts: float, timeout_s: float
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Per tick: the value of the newest fresh frame received at or before the tick, NaN before
    the first and after ``timeout_s`` without one; the arrival flag; the validity."""
    k = np.ceil(t_rel[fresh] / ts - 1e-9).astype(np.int64)
    v = values[fresh]
    inside = k < n
    k, v = k[inside], v[inside]
    arrival = np.zeros(n, dtype=np.uint8)
    arrival[k] = 1
    idx = np.searchsorted(k, np.arange(n), side="right") - 1  # newest frame at or before each tick
    held = np.where(idx >= 0, v[np.maximum(idx, 0)], np.nan)
    age = np.arange(n) - np.where(idx >= 0, k[np.maximum(idx, 0)], -(10**12))
    valid = age * ts <= timeout_s
    held[~valid] = np.nan
    return held, arrival, valid


def import_log(log: Path, dbc: Path, smap: SignalMap) -> ImportResult:
    """The record of ``log`` (see the module's doc); nothing is written."""
    log, dbc = Path(log), Path(dbc)
    db = _dbc(dbc)
    roles = {"motor_speed": (smap.motor_speed, "speed", "w1_rad_s"), "motor_torque": (smap.motor_torque, "torque", "T_mot_Nm")}
    if smap.torque_request is not None:
        roles["torque_request"] = (smap.torque_request, "torque", "T_ref_Nm")
    plan = {}  # column -> (message, [signals], factor, unit, resolution)
    for role, (ref, kind, col) in roles.items():
        msg, sig = _find_signal(db, ref.signal, f"{role}.signal")
        f, unit = _unit_factor(f"{role}", ref.unit, sig.unit, kind, smap.referral)
        plan[col] = (msg, [sig.name], f * ref.factor, unit, abs(sig.scale * f * ref.factor))
    wheel = [_find_signal(db, s, "wheel_speed.signals") for s in smap.wheel_speed.signals]
    msgs = {m.name for m, _ in wheel}
    if len(msgs) > 1:
        # the record's w2 is one message's frames (their arrivals are the observer's corrections):
        # a mean over messages sent at other times has no frame timing of its own
        raise LogImportError(f"wheel_speed.signals: the wheel speeds must be in one message, they are in {sorted(msgs)}; "
                             f"name the signals of one message (one driven wheel will do: "
                             f"signals = [{wheel[0][1].name!r}])")
    f, unit = _unit_factor("wheel_speed", smap.wheel_speed.unit, wheel[0][1].unit, "wheel", smap.referral)
    plan["w2_rad_s"] = (wheel[0][0], [s.name for _, s in wheel], f * smap.wheel_speed.factor, unit,
                        abs(wheel[0][1].scale * f * smap.wheel_speed.factor))  # fmt: skip
    messages = {m.name: m for m, *_ in plan.values()}
    counters = {name: (_counter_of(m) if smap.alive_counters else None) for name, m in messages.items()}
    # frames: receive times and decoded values per message
    wanted = {name: sorted({s for m, sigs, *_ in plan.values() if m.name == name for s in sigs}
                           | ({counters[name].name} if counters[name] else set())) for name in messages}  # fmt: skip
    times, values = {}, {}
    if log.suffix.lower() == ".mf4":
        times, mv = _read_mdf(log, dbc, wanted)
        for (name, s), v in mv.items():
            values.setdefault(name, {})[s] = v
    else:
        frames = read_frames(log, {m.frame_id for m in messages.values()})
        for name, m in messages.items():
            times[name] = frames[m.frame_id].t
            values[name] = _decode(m, frames[m.frame_id], wanted[name])
    for name, m in messages.items():
        if name not in times or times[name].size < 2:
            got = 0 if name not in times else times[name].size
            raise LogImportError(f"{log}: {got} frame(s) of message {name} (id 0x{m.frame_id:X}), which the signal "
                                 f"map uses for {[c for c, p in plan.items() if p[0].name == name]}; it needs a drive of them")  # fmt: skip
        for s in wanted[name]:
            if s not in values.get(name, {}):
                raise LogImportError(f"{log}: signal {s} of message {name} is not in the decoded log")
    t0 = min(float(times[name][0]) for name in messages)
    t1 = max(float(times[name][-1]) for name in messages)
    ts = smap.tick_s
    n = int(math.floor((t1 - t0) / ts + 1e-9)) + 1
    cols: dict[str, np.ndarray] = {"t_s": np.arange(n) * ts}
    meta_sig = {}
    timing = {}
    for name, m in messages.items():
        c = counters[name]
        timing[name] = _timing(times[name], values[name][c.name] if c else None, c.length if c else 0,
                               smap.timeout_periods)  # fmt: skip
    for col, (m, sigs, f, unit, res) in plan.items():
        tm = timing[m.name]
        v = np.mean(np.column_stack([values[m.name][s] for s in sigs]), axis=1) * f
        held, arrival, valid = _hold(times[m.name] - t0, v, tm["fresh"], n, ts, smap.timeout_periods * tm["period_s"])
        cols[col] = held
        cols[FRAME_COLUMNS[col]] = arrival.astype(np.float64)
        late_info = None
        if col == "w2_rad_s":
            cols["w2_valid"] = valid.astype(np.float64)
            cols["w2_rad_s"] = np.where(valid, held, 0.0)
            # (the fresh frames: a stale repeat is not a frame of the schedule, and is not taken)
            late, late_info = frame_lateness(times[m.name][tm["fresh"]])
            if late is not None:
                cols["w2_late_samples"] = _lateness_ticks(times[m.name][tm["fresh"]] - t0, late, n, ts)
        meta_sig[col] = {"message": m.name, "frame_id": int(m.frame_id), "signals": sigs, "unit": unit,
                         "to_record_factor": f, "resolution": res,
                         "alive_counter": counters[m.name].name if counters[m.name] else None,
                         **{k: v for k, v in tm.items() if k != "fresh"}}  # fmt: skip
        if late_info is not None:
            meta_sig[col]["lateness"] = late_info
    meta = {"format": IMPORT_FORMAT, "log": str(log), "dbc": str(dbc), "start_epoch_s": t0, "tick_s": ts,
            "n_ticks": n, "signals": meta_sig, "signal_map": smap.model_dump()}  # fmt: skip
    return ImportResult(cols, meta)


def timing_table(meta: dict) -> str:
    """The per-signal frame timing of an import as a text table."""
    head = f"{'column':<10} {'message':<20} {'frames':>8} {'period ms':>10} {'jitter ms':>10} {'lost':>6} {'stale':>6} {'gaps':>5} {'resolution':>11}"
    rows = [head, "-" * len(head)]
    for col, s in meta["signals"].items():
        rows.append(f"{col:<10} {s['message']:<20} {s['frames']:>8d} {1e3 * s['period_s']:>10.3f} {1e3 * s['jitter_s']:>10.3f} "
                    f"{s['lost']:>6d} {s['stale']:>6d} {len(s['gaps']):>5d} {s['resolution']:>11.4g}")  # fmt: skip
    for col, s in meta["signals"].items():
        la = s.get("lateness")
        if la is None:
            continue
        if la["estimated"]:
            rows.append(f"{col}: frames late against the sender's schedule (every {1e3 * la['sender_period_s']:.4g} ms): "
                        f"median {1e3 * la['lateness_p50_s']:.3g} ms, 95 % {1e3 * la['lateness_p95_s']:.3g} ms, "
                        f"most {1e3 * la['lateness_max_s']:.3g} ms (w2_late_samples; the frame ages of ocm replay)")  # fmt: skip
        else:
            rows.append(f"{col}: no frame ages: {la['reason']}")
    return "\n".join(rows)


def write_import(res: ImportResult, out: Path) -> tuple[Path, Path]:
    """The record as Parquet (the metadata in its schema, key ``ocm.import``) and the metadata
    beside it as ``<out>.json``."""
    out = Path(out)
    if out.suffix.lower() not in (".parquet", ".pq"):
        raise LogImportError(f"{out}: the record is written as Parquet; name it .parquet")
    side = out.with_suffix(".json")
    write_table(out, res.columns, metadata={"ocm.import": json.dumps(res.metadata)})
    side.write_text(json.dumps(res.metadata, indent=2))
    return out, side
