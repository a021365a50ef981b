"""Reading a flight log back: ``flightctl log info`` and ``flightctl log plot``.

The reader streams the file record by record (:class:`mcap.stream_reader.StreamReader`), so
a file cut short by a ``kill -9`` or a full disk reads up to its last complete chunk; what
went wrong after that is reported in :attr:`LogContents.problem`, never raised.
"""

from __future__ import annotations

import collections
import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from flightctl.figures import FlightArrays

#: Per-flight arrays are rebuilt from these topics (the rest are only counted).
FLIGHT_TOPICS = ("/vehicle/state", "/setpoint", "/motors", "/mode", "/failsafe", "/timing", "/log/stats", "/log")
RECORD_SIZE_LIMIT = 512 * 1024 * 1024  # a corrupt length field must not allocate gigabytes


class LogError(Exception):
    """The file is not a flight log at all (missing, not MCAP)."""


@dataclass
class LogContents:
    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    counts: collections.Counter = field(default_factory=collections.Counter)
    schemas: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    messages: dict[str, list[tuple[int, dict]]] = field(default_factory=lambda: collections.defaultdict(list))
    start_ns: int | None = None
    end_ns: int | None = None
    complete: bool = False  # the footer was reached after the writer's final metadata: closed properly
    problem: str | None = None  # why reading stopped early

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) * 1e-9


def read_log(path: str | Path, topics: tuple[str, ...] = FLIGHT_TOPICS) -> LogContents:
    """Everything readable in ``path``; messages of ``topics`` decoded, all topics counted."""
    path = Path(path)
    contents = LogContents(path)
    try:
        stream = open(path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror or exc}") from exc
    channels: dict[int, Channel] = {}
    schema_names: dict[int, str] = {}
    wanted = set(topics)
    with stream:
        reader = StreamReader(stream, record_size_limit=RECORD_SIZE_LIMIT)
        records = reader.records
        first = True
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except Exception as exc:  # noqa: BLE001 - truncated or corrupt: report, keep what was read
                if first:
                    raise LogError(f"{path}: not an MCAP flight log ({_describe(exc)})") from exc
                contents.problem = _describe(exc)
                break
            first = False
            if isinstance(record, Schema):
                schema_names[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    contents.problem = f"message on unknown channel {record.channel_id}"
                    continue
                topic = channel.topic
                contents.counts[topic] += 1
                t = record.log_time
                if contents.start_ns is None or t < contents.start_ns:
                    contents.start_ns = t
                if contents.end_ns is None or t > contents.end_ns:
                    contents.end_ns = t
                if topic in wanted:
                    try:
                        contents.messages[topic].append((t, json.loads(record.data)))
                    except ValueError:
                        contents.problem = f"undecodable message on {topic} at {t * 1e-9:.3f} s"
            elif isinstance(record, Metadata):
                contents.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Footer):
                # closed by the writer's close(), which writes its final metadata first (a
                # writer process that died on an error may still get a footer from the MCAP
                # library as it is torn down: without flightctl.final it is not complete)
                contents.complete = "flightctl.final" in contents.metadata
    for channel in channels.values():
        contents.schemas[channel.topic] = schema_names.get(channel.schema_id, "")
    return contents


def _describe(exc: Exception) -> str:
    name = type(exc).__name__
    text = str(exc)
    if isinstance(exc, (EndOfFile, struct.error)) or "end of file" in text.lower():
        return "the file ends in the middle of a record (truncated: the writer was killed or the disk filled)"
    return f"{name}: {text}" if text else name


# -- the flight, as arrays -----------------------------------------------------------------------------


def _nan_for_null(values) -> list[float]:
    return [math.nan if v is None else v for v in values]


def flight_arrays(contents: LogContents) -> FlightArrays:
    """State, setpoint and motor histories joined on their tick's log time. A tick whose
    setpoint or motor record was dropped has NaN there."""
    states = contents.messages.get("/vehicle/state", [])
    if not states:
        raise LogError(f"{contents.path}: no vehicle state in the log (nothing was flown?)")
    setpoints = {t: m for t, m in contents.messages.get("/setpoint", [])}
    motors = {t: m for t, m in contents.messages.get("/motors", [])}
    n = len(states)
    t0 = states[0][0]
    t_s = np.empty(n)
    pos, vel = np.empty((n, 3)), np.empty((n, 3))
    ref_p, ref_v = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    rotors = np.full((n, 4), np.nan)
    for k, (t, s) in enumerate(states):
        t_s[k] = (t - t0) * 1e-9
        pos[k] = _nan_for_null(s["position_m"])  # a non-finite value was logged as null
        vel[k] = _nan_for_null(s["velocity_m_s"])
        sp = setpoints.get(t)
        if sp is not None:
            if sp.get("position_m") is not None:
                ref_p[k] = _nan_for_null(sp["position_m"])
            if sp.get("velocity_m_s") is not None:
                ref_v[k] = _nan_for_null(sp["velocity_m_s"])
        mc = motors.get(t)
        if mc is not None:
            rotors[k] = _nan_for_null(mc["rotor_speed_rad_s"][:4])
    meta = contents.metadata.get("flightctl", {})
    return FlightArrays(meta.get("controller", "?"), "log", t_s, pos, vel, ref_p, ref_v, rotors)


class SetpointResponse(NamedTuple):
    latency_s: float  #: from the setpoint's arrival to the answering tick's HIL_ACTUATOR_CONTROLS
    ticks_passed: int  #: control ticks logged between the two (0: the first tick logged after it answered)


def setpoint_response_latencies_s(contents: LogContents, min_step_m: float = 0.05, window_s: float = 0.02) -> list[float]:
    """:func:`setpoint_responses`' latencies."""
    return [r.latency_s for r in setpoint_responses(contents, min_step_m, window_s)]


def setpoint_responses(contents: LogContents, min_step_m: float = 0.05, window_s: float = 0.02) -> list[SetpointResponse]:
    """For each position setpoint step received (a SET_POSITION_TARGET_LOCAL_NED whose position
    moved by at least ``min_step_m`` from the previous one's), the log time from its arrival to
    the HIL_ACTUATOR_CONTROLS of the tick that answered it: the first tick flying the new
    setpoint whose torque jump is at least half the largest jump within ``window_s`` of the
    arrival (a step answers with one big jump when the loop that sees it runs); and how many
    control ticks were logged between the two, so that a real-time tick that answered late
    (a wall-clock latency above one period) is told from a tick that let it pass. A step
    that was never flown is left out. Needs ``/mavlink``, ``/setpoint`` and ``/control``."""
    mavlink = contents.messages.get("/mavlink", [])
    setpoints = contents.messages.get("/setpoint", [])
    controls = contents.messages.get("/control", [])
    steps, last = [], None
    for t, m in mavlink:
        if m["direction"] == "in" and m["name"] == "SET_POSITION_TARGET_LOCAL_NED" and m["fields"]:
            f = m["fields"]
            ned = (f["x"], f["y"], f["z"])
            if last is not None and math.dist(ned, last) >= min_step_m:
                steps.append((t, (ned[1], ned[0], -ned[2])))  # NED -> ENU, as the edge converts
            if last is None or math.dist(ned, last) >= min_step_m:
                last = ned
    actuators = [t for t, m in mavlink if m["direction"] == "out" and m["name"] == "HIL_ACTUATOR_CONTROLS"]
    ticks = [t for t, _ in controls]
    torques = [m["torque_n_m"] for _, m in controls]
    jumps = [0.0] + [math.dist(a, b) for a, b in zip(torques, torques[1:])]
    flown = {t: m.get("position_m") for t, m in setpoints}
    latencies = []
    for t_rx, enu in steps:
        first = int(np.searchsorted(ticks, t_rx, side="right"))
        end = int(np.searchsorted(ticks, t_rx + window_s * 1e9, side="right"))
        window = [k for k in range(first, end)
                  if flown.get(ticks[k]) is not None and None not in flown[ticks[k]]
                  and math.dist(flown[ticks[k]], enu) < 1e-3]
        if not window:
            continue
        biggest = max(jumps[k] for k in window)
        k = next(k for k in window if jumps[k] >= 0.5 * biggest)
        # the tick's own actuator message: the last one sent by its stamp (in real time the
        # tick is logged after it sends; in lockstep both carry the tick's vehicle time)
        a = int(np.searchsorted(actuators, ticks[k], side="right")) - 1
        if a >= 0 and actuators[a] >= t_rx:
            latencies.append(SetpointResponse((actuators[a] - t_rx) * 1e-9, k - first))
    return latencies


# -- flightctl log info ---------------------------------------------------------------------------------


def summarize(contents: LogContents) -> dict:
    """What ``flightctl log info`` prints, as a JSON-able dict."""
    meta = contents.metadata.get("flightctl", {})
    final = contents.metadata.get("flightctl.final", {})
    modes = []
    for t, m in contents.messages.get("/mode", []):
        label = f"{m['mode']} ({'armed' if m['armed'] else 'disarmed'})"
        if not modes or modes[-1]["mode"] != label:
            modes.append({"t_s": _rel(contents, t), "mode": label})
    failsafes = [{"t_s": _rel(contents, t), "text": m["text"]} for t, m in contents.messages.get("/failsafe", [])]
    timing = contents.messages.get("/timing", [])
    stats = contents.messages.get("/log/stats", [])
    if final:
        dropped = int(final.get("dropped", 0))
    elif stats:
        dropped = int(stats[-1][1]["dropped"])
    else:
        dropped = 0

    def worst(key: str) -> float | None:
        values = [m[key] for _, m in timing if m.get(key) is not None]
        return max(values) if values else None

    ticks = sum(m["ticks"] for _, m in timing)
    return {
        "file": str(contents.path),
        "complete": contents.complete,
        "problem": contents.problem,
        "time_base": meta.get("time_base", "?"),
        "controller": meta.get("controller", "?"),
        "started_utc": meta.get("started_utc", "?"),
        "duration_s": round(contents.duration_s, 3),
        "channels": dict(sorted(contents.counts.items())),
        "modes": modes,
        "failsafes": failsafes,
        "loop_timing": {
            "ticks": ticks,
            "misses": int(timing[-1][1]["misses_total"]) if timing else 0,
            "worst_lateness_p99_us": worst("lateness_p99_us"),
            "worst_lateness_max_us": worst("lateness_max_us"),
            "worst_compute_p99_us": worst("compute_p99_us"),
        },
        "dropped_records": dropped,
    }


def _rel(contents: LogContents, t_ns: int) -> float:
    return round((t_ns - (contents.start_ns or 0)) * 1e-9, 3)


def format_summary(info: dict) -> str:
    lines = [f"{info['file']}"]
    status = "complete" if info["complete"] else "INCOMPLETE (not closed properly)"
    lines.append(f"  {status}; controller {info['controller']}; time base {info['time_base']}; "
                 f"started {info['started_utc']}")
    if info["problem"]:
        lines.append(f"  read stopped early: {info['problem']}")
    lines.append(f"  duration {info['duration_s']:.2f} s")
    lines.append("  channels:")
    for topic, count in info["channels"].items():
        lines.append(f"    {topic:<16} {count:>9}")
    lines.append("  modes: " + (", ".join(f"{m['t_s']:.2f} s {m['mode']}" for m in info["modes"]) or "none"))
    lines.append("  failsafes: " + ("; ".join(f"{f['t_s']:.2f} s {f['text']}" for f in info["failsafes"]) or "none"))
    lt = info["loop_timing"]

    def us(v):
        return "n/a" if v is None else f"{v:.0f} us"

    lines.append(f"  loop timing: {lt['ticks']} ticks, {lt['misses']} missed, worst window lateness p99 "
                 f"{us(lt['worst_lateness_p99_us'])} (max {us(lt['worst_lateness_max_us'])}), compute p99 "
                 f"{us(lt['worst_compute_p99_us'])}")
    lines.append(f"  dropped records: {info['dropped_records']}")
    return "\n".join(lines)
