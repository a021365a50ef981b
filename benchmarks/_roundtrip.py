"""The machine's speed as issue 3 states it: one MAVLink round trip over loopback.

Issue 3 gives its 20x lockstep target together with what a MAVLink round trip over loopback
took on this machine when it was written (54-80 us, 42-62 us under uvloop). This measures
the same thing in the same run as the stack, so that a real-time factor can be read against
how fast the machine was at the time (its speed moves by up to 2x within a day).

Two processes ping-pong over TCP on loopback, on the event loop the stack runs
(:func:`flightctl.mavlink.eventloop.loop_factory`): one packs a HIL_SENSOR with pymavlink and
sends it, the other parses it with pymavlink and answers with a HIL_ACTUATOR_CONTROLS,
which the first parses before it sends the next. Neither is pinned to a CPU.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import statistics
import time

ROUND_TRIPS = 2000  # per batch
BATCHES = 5


def _mav():
    from pymavlink.dialects.v20 import common as mavlink

    return mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


class _Answer(asyncio.Protocol):
    """The peer: every HIL_SENSOR parsed is answered with a HIL_ACTUATOR_CONTROLS."""

    def __init__(self) -> None:
        self.mav = _mav()

    def connection_made(self, transport) -> None:
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        for _ in self.mav.parse_buffer(data) or ():
            self.transport.write(self.mav.hil_actuator_controls_encode(0, [0.5] * 16, 0, 1).pack(self.mav))


def _serve(port: multiprocessing.Queue) -> None:
    from flightctl.mavlink.eventloop import run

    async def main() -> None:
        server = await asyncio.get_running_loop().create_server(_Answer, "127.0.0.1", 0)
        port.put(server.sockets[0].getsockname()[1])
        await asyncio.sleep(600.0)

    run(main())


class _Ask(asyncio.Protocol):
    def __init__(self, done: asyncio.Future, n: int) -> None:
        self.mav, self.done, self.left = _mav(), done, n
        self.t0 = 0.0

    def connection_made(self, transport) -> None:
        self.transport = transport
        self.t0 = time.perf_counter()
        self.send()

    def send(self) -> None:
        msg = self.mav.hil_sensor_encode(0, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0.2, 0.0, 0.4, 1013.0, 0.0, 0.0, 20.0,
                                         0x1FFF)
        self.transport.write(msg.pack(self.mav))

    def data_received(self, data: bytes) -> None:
        for _ in self.mav.parse_buffer(data) or ():
            self.left -= 1
            if self.left > 0:
                self.send()
            elif not self.done.done():
                self.done.set_result((time.perf_counter() - self.t0))


def round_trip_us() -> float:
    """Median over BATCHES of the mean MAVLink round trip (us) in a batch of ROUND_TRIPS."""
    from flightctl.mavlink.eventloop import run

    ctx = multiprocessing.get_context("spawn")
    port: multiprocessing.Queue = ctx.Queue()
    peer = ctx.Process(target=_serve, args=(port,), daemon=True)
    peer.start()
    try:
        tcp_port = port.get(timeout=60.0)

        async def batch() -> float:
            loop = asyncio.get_running_loop()
            done = loop.create_future()
            transport, _ = await loop.create_connection(lambda: _Ask(done, ROUND_TRIPS), "127.0.0.1", tcp_port)
            try:
                return await asyncio.wait_for(done, 60.0) / ROUND_TRIPS * 1e6
            finally:
                transport.close()

        async def main() -> list[float]:
            await batch()  # warm up: imports, first connection
            return [await batch() for _ in range(BATCHES)]

        return statistics.median(run(main()))
    finally:
        peer.terminate()
        peer.join(10.0)


if __name__ == "__main__":
    print(f"MAVLink round trip over loopback: {round_trip_us():.1f} us")
