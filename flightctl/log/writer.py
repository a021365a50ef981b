"""The flight log writer: turns logged items into an MCAP file. Synchronous and
single-threaded; :mod:`flightctl.log.process` runs it in its own process, off the daemon's
interpreter, so neither its CPU time nor its disk writes ever hold up a control tick.

Durability: :meth:`LogWriter.maybe_flush` closes the chunk in progress and flushes it to the
operating system every ``flush_interval_s`` of log time or of wall time, whichever comes
first (0.25 s by default), so after a ``kill -9`` the file reads up to its last chunk and
loses at most that long of flight. :meth:`LogWriter.close` writes the summary and index.

Items (built by the daemon's hot path, see :class:`flightctl.log.process.FlightLog`):

* ``("tick", Tick)``: one attitude-loop tick;
* ``("mavlink", t_ns, direction, peer, address, bytes)``: bytes sent or received on a link;
* ``("text", t_ns, severity, text, failsafe, name)``: a STATUSTEXT, event or failsafe.
"""

from __future__ import annotations

import collections
import contextlib
import datetime as dt
import time
from pathlib import Path

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from pymavlink.dialects.v20 import common as mavlink

from flightctl.log import records
from flightctl.log.records import FrameSplitter, Tick
from flightctl.log.schemas import CHANNELS, SCHEMAS, schema_bytes

PROFILE = ""  # no ROS profile: plain JSON channels
TICK, DATAGRAM, TEXT = "tick", "mavlink", "text"
STREAM_PEERS = frozenset({"sim"})  # links over TCP (the simulator's); the others are UDP datagrams
KINDS = (TICK, DATAGRAM, TEXT)


@contextlib.contextmanager
def _mcap_io():
    """The MCAP writer's I/O failure (FoxgloveError, a RuntimeError, from whichever call
    reached the file) raised as the OSError a file write raises, which the writer process
    reports to the daemon by name."""
    try:
        yield
    except RuntimeError as exc:
        raise OSError(f"writing the MCAP file failed: {exc}") from exc


def log_file_name(started: dt.datetime | None = None) -> str:
    """``flightctl-YYYYmmdd-HHMMSS-ffffff.mcap`` (UTC start time): unique per run, sorts by time."""
    started = started or dt.datetime.now(dt.timezone.utc)
    return started.strftime("flightctl-%Y%m%d-%H%M%S-%f.mcap")


class LogWriter:
    """Write items into ``path`` (MCAP, JSON channels of :mod:`flightctl.log.schemas`).

    ``metadata`` (name -> string map) is written first: the daemon puts the time base, the
    controller and the parameters in force there. ``decode_peers`` are the links whose
    MAVLink fields are decoded into the log (the ground-station links); the others (the
    simulator's 1 kHz sensor stream) are logged by id and raw bytes only. ``pose_every``
    decimates the Foxglove pose and transform (its 3-D view needs tens of Hz, not 500).
    ``write_delay_s`` makes every chunk write that much slower: an emulated slow disk for
    tests and benchmarks. ``dropped`` (by kind) is kept by whoever feeds the writer and
    is written with the stats.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, dict[str, str]] | None = None,
        *,
        flush_interval_s: float = 0.25,
        pose_every: int = 10,
        decode_peers: tuple[str, ...] = ("api", "gcs"),
        write_delay_s: float = 0.0,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        # Foxglove's MCAP writer (Rust): ~1.5 us a message, where mcap's pure-Python writer
        # took ~20 us, 8 messages a lockstep exchange (the writer process was a logged
        # flight's bound). Its own context: these channels reach this file and nothing else.
        # One thread: the writer process must not take a second core from the flight.
        self._context = foxglove.Context()
        try:
            self._open_mcap(metadata)
        except OSError:
            self._file.close()
            raise
        self._flush_ns = int(flush_interval_s * 1e9)
        self._flush_wall_s = flush_interval_s
        self._pose_every = max(int(pose_every), 1)
        self._decode_peers = decode_peers
        self._write_delay_s = write_delay_s
        self.dropped: dict[str, int] = dict.fromkeys(KINDS, 0)
        self.written = 0
        self.counts: collections.Counter[str] = collections.Counter()
        self._closed = False
        self._splitters: dict[tuple[str, str], FrameSplitter] = {}
        self._decoders: dict[tuple[str, str], mavlink.MAVLink] = {}
        self._timing = records.TimingWindow("attitude")
        self._ticks_seen = 0
        self._last_mode: tuple[bool, str] | None = None
        self._last_log_ns = 0
        self._last_flush_ns = 0
        self._last_flush_wall = time.monotonic()

    def _open_mcap(self, metadata: dict[str, dict[str, str]] | None) -> None:
        with _mcap_io():
            self._mcap = foxglove.open_mcap(self._file, context=self._context, writer_options=MCAPWriteOptions(
                compression=MCAPCompression.Zstd, chunk_size=16 * 1024 * 1024, profile=PROFILE, compression_threads=0))
            schemas = {name: foxglove.Schema(name=name, encoding="jsonschema", data=schema_bytes(name)) for name in SCHEMAS}
            self._channels = {
                topic: foxglove.Channel(topic, schema=schemas[schema], message_encoding="json", context=self._context)
                for topic, schema in CHANNELS.items()
            }
            # each channel's own log call: Channel.log's checks of what it is given, skipped (bytes, always)
            self._log_to = {topic: channel.base.log for topic, channel in self._channels.items()}
            for name, data in (metadata or {}).items():
                self._mcap.write_metadata(name, {k: str(v) for k, v in data.items()})
            self._mcap.flush()

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())

    def _add(self, topic: str, t_ns: int, message: dict) -> None:
        t_ns = max(int(t_ns), 0)
        self._log_to[topic](records.encode(message), t_ns)
        self.counts[topic] += 1
        self.written += 1
        if t_ns > self._last_log_ns:
            self._last_log_ns = t_ns

    def write(self, item: tuple) -> None:
        kind = item[0]
        if kind == TICK:
            tick: Tick = item[1]
            if type(tick) is tuple:  # from the daemon's FlightLog: flattened (records.flat_tick)
                tick = records.tick_from_flat(tick)
            self._ticks_seen += 1
            for topic, message in records.tick_messages(tick, self._ticks_seen % self._pose_every == 1):
                self._add(topic, tick.t_ns, message)
            mode = (tick.armed, tick.mode)
            if mode != self._last_mode:
                self._last_mode = mode
                self._add("/mode", tick.t_ns, records.mode_message(tick))
            timing = self._timing.add(tick)
            if timing is not None:
                self._add("/timing", tick.t_ns, timing)
        elif kind == DATAGRAM:
            _, t_ns, direction, peer, address, data = item
            key = (direction, peer)
            splitter = self._splitters.get(key)
            if splitter is None and peer in STREAM_PEERS:
                splitter = self._splitters[key] = FrameSplitter()
            decoder = None
            if peer in self._decode_peers:
                decoder = self._decoders.get(key)
                if decoder is None:
                    decoder = self._decoders[key] = mavlink.MAVLink(None)
                    decoder.robust_parsing = True
            label = f"{peer} {address}" if address else peer
            if peer in STREAM_PEERS:  # TCP: a read ends anywhere, the rest comes in the next one
                frames, tail = splitter.feed(data), b""
            else:  # UDP: each datagram on its own
                frames, tail = records.split_datagram(data)
            for frame in frames:
                fields = records.decoded_fields(decoder, frame) if decoder is not None else None
                self._add("/mavlink", t_ns, records.mavlink_message(t_ns, direction, label, frame, fields))
            if tail:
                self._add("/mavlink", t_ns, records.mavlink_message(t_ns, direction, label, tail, None, truncated=True))
        elif kind == TEXT:
            _, t_ns, severity, text, failsafe, name = item
            self._add("/log", t_ns, records.log_message(t_ns, severity, text, name))
            if failsafe:
                self._add("/failsafe", t_ns, {"timestamp": records.stamp(t_ns), "text": text, "severity": severity})
        else:
            raise ValueError(f"unknown log item kind {kind!r}")

    def _stats_message(self) -> dict:
        return {"timestamp": records.stamp(self._last_log_ns), "written": self.written,
                "dropped": self.dropped_total, "dropped_by_kind": dict(self.dropped)}

    def maybe_flush(self) -> bool:
        """Close the chunk if ``flush_interval_s`` of log time or wall time has passed."""
        if (self._last_log_ns - self._last_flush_ns >= self._flush_ns
                or time.monotonic() - self._last_flush_wall >= self._flush_wall_s):
            self.flush()
            return True
        return False

    def flush(self) -> None:
        if self._write_delay_s > 0.0:
            time.sleep(self._write_delay_s)  # an emulated slow disk
        self._add("/log/stats", self._last_log_ns, self._stats_message())
        with _mcap_io():
            self._mcap.flush()
        self._last_flush_ns = self._last_log_ns
        self._last_flush_wall = time.monotonic()

    def close(self, final_metadata: dict[str, str] | None = None) -> None:
        """Write the last timing window, the stats, the final metadata, the summary and the
        index, and close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            timing = self._timing.summary(self._last_log_ns)
            if timing is not None:
                self._add("/timing", self._last_log_ns, timing)
            self._add("/log/stats", self._last_log_ns, self._stats_message())
            final = {"written": str(self.written), "dropped": str(self.dropped_total),
                     "ended_utc": dt.datetime.now(dt.timezone.utc).isoformat()}
            final.update(final_metadata or {})
            with _mcap_io():
                self._mcap.write_metadata("flightctl.final", final)
                self._mcap.close()
        finally:
            self._file.close()
