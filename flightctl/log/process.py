"""The flight log in its own process, so logging never delays a control tick.

The daemon side (:class:`FlightLog`) appends one tuple per item to a list, and every
``ship_every`` ticks (or ``max_batch`` items) pickles the list into one message on an
``AF_UNIX`` ``SOCK_SEQPACKET`` socket pair: messages are atomic (a batch is sent whole or
not at all), ordered, and the child sees end-of-file when the daemon goes away. The send is
non-blocking; when the writer process has fallen so far behind that the socket buffer is
full, the batch is dropped and its items counted by kind. Nothing on this path waits for
the disk or shares an interpreter lock with the writer.

In lockstep (``backpressure_s`` > 0) a full socket is waited on instead, for at most that
long of wall time: sim time stands still meanwhile, so no tick is late in the only clock
the flight knows, and a lockstep log (a test's, a benchmark's) is complete even when the
stack runs faster than the writer. A writer stuck longer than that drops records as in
real time. The writer's backlog is also kept short in lockstep (about half a second of sim
time in its queue and socket), since what is queued is what a ``kill -9`` loses.

The writer process (``python -m flightctl.log.process``) receives batches in a thread into a
bounded queue (overflow is dropped and counted too) and writes them with
:class:`~flightctl.log.writer.LogWriter` in its main thread. On the daemon's ``close()``, or
on end-of-file when the daemon died without one, it drains the queue and finalises the file.
If the writer process itself is killed, the file still reads up to its last chunk (at most
``flush_interval_s`` of flight, 0.25 s by default, is lost).

Measured in ``benchmarks/bench_logging.py``.
"""

from __future__ import annotations

import collections
import os
import pickle
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from flightctl.log.records import Tick, flat_tick
from flightctl.log.writer import DATAGRAM, KINDS, TEXT, TICK, LogWriter

MAX_MESSAGE_BYTES = 4 * 1024 * 1024
SOCKET_BUFFER_BYTES = 4 * 1024 * 1024  # the kernel caps this at net.core.wmem_max
#: Lockstep bounds the writer's backlog, so that a kill -9 loses less than a second: about
#: 2000 items are 1 s of sim time (500 ticks, ~1500 frames), a 20 ms batch is ~30 KiB; so
#: queue and socket hold ~0.15 s each, and the chunk in progress at most 0.25 s more (measured under heavy load: 0.5 s chunks lost 1.2 s).
LOCKSTEP_QUEUE_LIMIT = 300
LOCKSTEP_SOCKET_BUFFER_BYTES = 224 * 1024


class LogOpenError(OSError):
    """The flight log file could not be created (the message says which and why)."""


class FlightLog:
    """The daemon's handle on the writer process (see the module docstring)."""

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, dict[str, str]] | None = None,
        *,
        ship_every: int = 10,
        max_batch: int = 256,
        write_delay_s: float = 0.0,
        queue_limit: int = 100_000,
        backpressure_s: float = 0.0,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        if backpressure_s > 0.0:
            queue_limit = min(queue_limit, LOCKSTEP_QUEUE_LIMIT)
        buffer_bytes = LOCKSTEP_SOCKET_BUFFER_BYTES if backpressure_s > 0.0 else SOCKET_BUFFER_BYTES
        for sock in (parent, child):
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, buffer_bytes)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, buffer_bytes)
            except OSError:
                pass
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "flightctl.log.process", str(child.fileno())],
            pass_fds=(child.fileno(),), env=env, stdin=subprocess.DEVNULL,
        )
        child.close()
        self._sock = parent
        start = {"path": str(self.path), "metadata": metadata or {}, "write_delay_s": write_delay_s,
                 "queue_limit": queue_limit, "backpressure": backpressure_s > 0.0}
        parent.sendall(pickle.dumps(("start", start)))
        self._await_started(parent)
        parent.setblocking(False)
        self._batch: list[tuple] = []
        self._ticks = 0
        self._ship_every = ship_every
        self._max_batch = max_batch
        self._backpressure_s = backpressure_s
        self._stalled = False
        self.dropped: dict[str, int] = dict.fromkeys(KINDS, 0)  # dropped here (the writer counts its own)
        self.error: str | None = None
        self._closed = False

    def _await_started(self, sock: socket.socket, timeout_s: float = 30.0) -> None:
        """The writer says whether it could create the file; raise :class:`LogOpenError` if not."""
        sock.settimeout(timeout_s)
        try:
            reply = sock.recv(MAX_MESSAGE_BYTES)
        except OSError as exc:
            reply, why = b"", str(exc)
        else:
            why = "the writer process exited"
        if reply:
            kind, detail = pickle.loads(reply)
            if kind == "started":
                return
            why = detail
        sock.close()
        try:
            self._proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
        raise LogOpenError(f"cannot write the flight log {self.path}: {why} (use --log-dir DIR or --no-log)")

    # -- the hot path -------------------------------------------------------------------------------

    def tick(self, tick: Tick) -> None:
        self.tick_flat(flat_tick(tick))

    def tick_flat(self, flat: tuple) -> None:
        """One tick, already flattened (:func:`~flightctl.log.records.flat_tick_of`)."""
        self._batch.append((TICK, flat))
        self._ticks += 1
        if self._ticks >= self._ship_every or len(self._batch) >= self._max_batch:
            self.ship()

    def datagram(self, t_ns: int, direction: str, peer: str, address: str, data: bytes) -> None:
        """Bytes sent or received on link ``peer`` (``"in"``/``"out"``), whole frames or not."""
        self._batch.append((DATAGRAM, t_ns, direction, peer, address, data))
        if len(self._batch) >= self._max_batch:
            self.ship()

    def text(self, t_ns: int, severity: int, text: str, *, failsafe: bool = False, name: str = "flightctl") -> None:
        """A STATUSTEXT, an event or a failsafe (``failsafe`` also lists it on /failsafe)."""
        self._batch.append((TEXT, t_ns, severity, text, failsafe, name))
        if len(self._batch) >= self._max_batch:
            self.ship()

    def ship(self) -> None:
        """Send what is batched to the writer process, or drop it if the writer is behind."""
        batch, self._batch = self._batch, []
        self._ticks = 0
        if not batch or self._closed:
            return
        data = pickle.dumps(("batch", batch, self.dropped), protocol=pickle.HIGHEST_PROTOCOL)
        try:
            try:
                self._sock.send(data)
                self._stalled = False
            except (BlockingIOError, InterruptedError):
                if self._backpressure_s <= 0.0 or self._stalled or not self._send_waiting(data):
                    self._stalled = self._backpressure_s > 0.0  # drop, not wait again, until it recovers
                    self._count_dropped(batch)
        except OSError as exc:  # the writer process is gone (killed, crashed)
            self._count_dropped(batch)
            if self.error is None:
                self.error = f"log writer process gone: {exc}"

    def _send_waiting(self, data: bytes) -> bool:
        """Lockstep only: wait up to ``backpressure_s`` of wall time for room. Sim time does
        not move while the daemon waits, so no tick is late; a writer stuck for longer
        (a dead disk) costs dropped records, not a stalled simulation."""
        deadline = time.monotonic() + self._backpressure_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return False
            select.select([], [self._sock], [], min(remaining, 0.01))
            try:
                self._sock.send(data)
                return True
            except (BlockingIOError, InterruptedError):
                continue

    def _count_dropped(self, batch: list[tuple]) -> None:
        for item in batch:
            self.dropped[item[0]] += 1

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())

    # -- closing ------------------------------------------------------------------------------------

    def close(self, final_metadata: dict[str, str] | None = None, timeout_s: float = 30.0) -> dict:
        """Send what is left, ask the writer to finalise, wait for it. Returns the writer's
        counts (``written``, ``dropped``) as it reported them; idempotent."""
        if self._closed:
            return {}
        self.ship()
        self._closed = True
        self._sock.setblocking(True)
        self._sock.settimeout(timeout_s)
        result: dict = {}
        try:
            self._sock.sendall(pickle.dumps(("close", final_metadata or {}, self.dropped)))
            reply = self._sock.recv(MAX_MESSAGE_BYTES)
            if reply:
                result = pickle.loads(reply)
        except OSError as exc:
            if self.error is None:
                self.error = f"log writer did not finish: {exc}"
        finally:
            self._sock.close()
        try:
            self._proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        return result

    @property
    def pid(self) -> int:
        return self._proc.pid


# -- the writer process -------------------------------------------------------------------------------


def _serve(sock: socket.socket) -> int:
    kind, start = pickle.loads(sock.recv(MAX_MESSAGE_BYTES))
    if kind != "start":
        print(f"flightctl log writer: expected a start message, got {kind!r}", file=sys.stderr)
        return 2
    if not start.get("backpressure"):
        _background_priority()
    try:
        writer = LogWriter(start["path"], start["metadata"], write_delay_s=start["write_delay_s"])
    except OSError as exc:
        sock.sendall(pickle.dumps(("failed", exc.strerror or str(exc))))
        return 1
    sock.sendall(pickle.dumps(("started", None)))
    queue: collections.deque = collections.deque()
    limit = int(start["queue_limit"])
    backpressure = bool(start.get("backpressure"))
    own_drops = dict.fromkeys(KINDS, 0)
    sender_drops = dict.fromkeys(KINDS, 0)
    done = threading.Event()
    wake = threading.Event()
    closing: list = []  # [final_metadata] once the daemon asked to close

    def receive() -> None:
        try:
            while True:
                data = sock.recv(MAX_MESSAGE_BYTES)
                if not data:  # the daemon is gone without close(): finalise what we have
                    break
                message = pickle.loads(data)
                sender_drops.update(message[2])
                if message[0] == "close":
                    closing.append(message[1])
                    break
                if backpressure:  # lockstep: leave the rest in the socket, so the daemon waits
                    while len(queue) >= limit:
                        wake.set()
                        time.sleep(0.002)
                    queue.extend(message[1])  # whole batches: the limit bounds the backlog, never drops
                else:
                    for item in message[1]:
                        if len(queue) >= limit:
                            own_drops[item[0]] += 1
                        else:
                            queue.append(item)
                wake.set()
        finally:
            done.set()
            wake.set()

    threading.Thread(target=receive, name="receive", daemon=True).start()
    while True:
        wake.wait(0.1)
        wake.clear()
        while queue:
            writer.write(queue.popleft())
            if len(queue) % 64 == 0:
                writer.dropped = {k: own_drops[k] + sender_drops[k] for k in KINDS}
                writer.maybe_flush()
        writer.dropped = {k: own_drops[k] + sender_drops[k] for k in KINDS}
        writer.maybe_flush()
        if done.is_set() and not queue:
            break
    final = closing[0] if closing else {"closed_by": "end of file: the daemon stopped without closing the log"}
    writer.close(final)
    if closing:
        try:
            sock.sendall(pickle.dumps({"written": writer.written, "dropped": writer.dropped_total}))
        except OSError:
            pass
    return 0


def _background_priority() -> None:
    """Real time: the kernel runs the daemon and the simulator first (SCHED_IDLE: any runnable
    normal task preempts the writer at once). At the default priority the writer's CPU
    (about a sixth of a core) raised the 500 Hz loop's misses from 0.1 % to 3-4 % on a
    2-core machine; nice 19 left 0.8-1.3 %; SCHED_IDLE 0.04-0.19 %, as without a log.
    Not in lockstep: there the daemon waits for the writer (backpressure), so starving it
    would only slow the simulation."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):  # not Linux: the lowest nice level instead
        try:
            os.nice(19)
        except OSError:
            pass


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or not argv[0].isdigit():
        print("usage: python -m flightctl.log.process FD  (started by flightctl serve)", file=sys.stderr)
        return 2
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the daemon closes us
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # so does SIGTERM from a launcher: wait for close or EOF
    sock = socket.socket(fileno=int(argv[0]))
    try:
        return _serve(sock)
    finally:
        sock.close()


if __name__ == "__main__":
    sys.exit(main())
