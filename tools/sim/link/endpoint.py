"""The asyncio UDP server of the simulated vehicle: pacing, sockets, ground truth.

Design
------
- One non-blocking UDP socket registered with ``loop.add_reader``: every readiness event
  drains *all* queued datagrams into an input queue (asyncio's datagram transport reads
  one datagram per loop iteration, too few for a sim running many times faster than real
  time). Sends are plain non-blocking ``sendto``; a full socket buffer drops the packet
  (counted in ``tx_dropped``), as a real autopilot's UDP output does. No transport buffer,
  so memory is bounded.
- Input is applied at tick boundaries: before each physics tick the queued datagrams are
  decoded and handled (replies are sent at once), then the tick runs and its due messages
  are sent. With no input the output is a pure function of the seed.
- Pacing: ``time_scale > 0`` wakes up every ``batch_s`` of wall time and advances the
  simulation to ``time_scale x`` the elapsed wall time (so 2 ms batches at real time, 8 ms
  of sim per wake-up at 4x). When the CPU cannot keep up by more than ``max_lag_s`` the
  schedule is re-anchored (``pacing_slips``) instead of bursting to catch up.
  ``time_scale == 0`` is lockstep as fast as possible: ``lockstep_batch_ticks`` ticks,
  then one yield to the event loop (which is when datagrams are read).
- ``paced=False``: the simulation only moves when the owner calls :meth:`advance` (tests
  that drive the sim in lockstep from the same event loop).

Destinations: the configured ``peer`` and, with ``reply_to_last_sender``, the address that
last sent a datagram containing valid MAVLink (UDP "udpin" behaviour). The same packets go
to both (one logical channel).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import socket
import struct
import time
from collections import deque
from pathlib import Path
from typing import Any

from dynest.companion.config import to_mapping
from dynest.companion.errors import ConfigError
from dynest.tools.sim.link.stats import LinkStats
from dynest.tools.sim.link.truth import TruthWriter
from dynest.tools.sim.link.vehicle_link import VehicleLink

__all__ = ["SimEndpoint"]

log = logging.getLogger(__name__)

_RX_QUEUE_MAX = 4096
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", None)
_ANC_SIZE = socket.CMSG_SPACE(16) if hasattr(socket, "CMSG_SPACE") else 64
_RX_MAX_SIZE = 65535


class SimEndpoint:
    """The simulated vehicle as a MAVLink2 UDP endpoint inside a running event loop.

    ::

        ep = SimEndpoint(cfg, duration_s=5.0)
        await ep.start()
        print(ep.address)          # ("127.0.0.1", 43567)
        await ep.wait_done()       # or: await ep.advance(1.0) with paced=False
        await ep.stop()            # closes the socket, writes the ground truth

    ``out_dir`` (or ``cfg.truth.out_dir`` when ``cfg.truth.enabled``) receives the ground
    truth; ``out_dir`` given explicitly turns it on. ``duration_s`` is simulated seconds
    (None = until :meth:`stop`).
    """

    def __init__(
        self,
        cfg: Any,
        *,
        out_dir: str | Path | None = None,
        duration_s: float | None = None,
        paced: bool = True,
        world: Any = None,
        unix_time_at_boot_us: int | None = None,
        scenario: Any = None,
    ) -> None:
        import numpy as np

        from dynest.tools.sim.link.faults import LinkFaults
        from dynest.tools.sim.world import World

        self.cfg = cfg
        self.world = world if world is not None else World(cfg)
        if unix_time_at_boot_us is None:
            unix_time_at_boot_us = cfg.mavlink.unix_time_at_boot_us
        if unix_time_at_boot_us is None:
            unix_time_at_boot_us = int(time.time() * 1e6) - self.world.t_us
        self.link = VehicleLink(self.world, cfg.mavlink, unix_time_at_boot_us=unix_time_at_boot_us)
        self.stats: LinkStats = self.link.stats
        self.paced = paced
        if duration_s is not None and not duration_s >= 0.0:
            raise ValueError(f"duration_s must be >= 0, got {duration_s!r}")
        self._end_us = (
            None if duration_s is None else self.world.t_us + int(round(duration_s * 1e6))
        )
        if out_dir is not None:
            self.out_dir: Path | None = Path(out_dir)
        elif cfg.truth.enabled:
            self.out_dir = Path(cfg.truth.out_dir)
        else:
            self.out_dir = None
        self.truth_writer: TruthWriter | None = None
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._rx: deque[tuple[bytes, Any]] = deque()
        self._peer: Any = None
        self._last_sender: Any = None
        self._dests: tuple[Any, ...] = ()
        self._task: asyncio.Task | None = None
        self._done = asyncio.Event()
        self._stopped = False
        self._tick_us = self.world.tick_us
        self._wall_tick_s = 0.0  # time spent in world.step() (bench)
        self._send_warned = False
        # pacing anchor (wall0, sim0_us, scale) for datagram arrival times; None = lockstep
        self._anchor: tuple[float, int, float] | None = None
        self._kernel_stamps = False
        # paced runs, for latency benchmarks: (HIGHRES_IMU time_usec, the tick that sent it,
        # the simulated time at which it actually left: later than the tick by the pacing's
        # own delay); the last 100k
        self.imu_sends: deque[tuple[int, int, float]] = deque(maxlen=100_000)
        # scripted link faults (own RNG stream, apart from the world's) and the scenario
        self.faults = LinkFaults(np.random.default_rng([int(cfg.seed), 0x5CE7A110]))
        self.scenario = scenario
        self.scenario_runner = None
        if scenario is not None:
            from dynest.tools.sim.scenario import ScenarioRunner

            self.scenario_runner = ScenarioRunner(scenario, self, start_us=self.world.t_us)

    # -- lifecycle ---------------------------------------------------------------------

    async def start(self) -> None:
        """Bind the socket, open the truth files, start pacing (if ``paced``)."""
        if self._sock is not None:
            raise RuntimeError("SimEndpoint already started")
        self._loop = asyncio.get_running_loop()
        m = self.cfg.mavlink
        host, port = m.bind_address
        try:
            infos = await self._loop.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
            family, _, _, _, addr = infos[0]
            sock = socket.socket(family, socket.SOCK_DGRAM)
            try:
                sock.setblocking(False)
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
                if self.paced and _SO_TIMESTAMPNS is not None:  # kernel receive times
                    try:
                        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                        self._kernel_stamps = True
                    except OSError:
                        self._kernel_stamps = False
                sock.bind(addr)
            except BaseException:
                sock.close()
                raise
        except OSError as exc:
            raise ConfigError(f"sim.mavlink.bind: cannot bind UDP {m.bind}: {exc}") from exc
        self._sock = sock
        peer = m.peer_address
        if peer is not None:
            try:
                pinfos = await self._loop.getaddrinfo(
                    peer[0], peer[1], family=sock.family, type=socket.SOCK_DGRAM
                )
            except OSError as exc:
                sock.close()
                self._sock = None
                raise ConfigError(f"sim.mavlink.peer: cannot resolve {m.peer}: {exc}") from exc
            self._peer = pinfos[0][4]
        self._update_dests()
        self._loop.add_reader(sock.fileno(), self._on_readable)
        if self.out_dir is not None:
            self.link.events.open(self.out_dir)
            self.truth_writer = TruthWriter(
                self.out_dir,
                rate_hz=self.cfg.truth.rate_hz,
                chunk_rows=self.cfg.truth.chunk_rows,
                metadata=self._truth_metadata(),
            )
        if self.paced:
            self._task = asyncio.create_task(self._run(), name="dynest-sim-pacing")

    async def stop(self) -> None:
        """Stop pacing, close the socket, finalise the ground truth; idempotent."""
        if self._stopped:
            return
        self._stopped = True
        task, self._task = self._task, None
        failure: BaseException | None = None
        if task is not None:
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
            except Exception as exc:  # noqa: BLE001 - re-raised after the clean-up
                failure = exc
        self._close_socket()
        try:
            if self.truth_writer is not None:
                self.truth_writer.update_metadata(
                    end_t_us=int(self.world.t_us), link_stats=self.stats.as_dict()
                )
                self.truth_writer.close()
        finally:
            self.link.events.close()
            self._done.set()
        if failure is not None:
            raise failure

    async def __aenter__(self) -> SimEndpoint:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def wait_done(self) -> None:
        """Until ``duration_s`` of simulated time has run (or :meth:`stop`)."""
        await self._done.wait()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    @property
    def address(self) -> tuple[str, int]:
        """The bound local (host, port)."""
        if self._sock is None:
            raise RuntimeError("SimEndpoint not started")
        name = self._sock.getsockname()
        return name[0], name[1]

    @property
    def destinations(self) -> tuple[Any, ...]:
        return self._dests

    @property
    def t_us(self) -> int:
        return self.world.t_us

    @property
    def events(self):
        """The vehicle-side record: a deque of the last 100k ``VehicleEvent``."""
        return self.link.events.events

    @property
    def event_counts(self) -> dict[str, int]:
        return self.link.events.counts

    @property
    def params(self):
        """The autopilot's parameters (``ParamStore``)."""
        return self.link.params

    @property
    def personality(self):
        return self.link.personality

    # -- stepping ----------------------------------------------------------------------

    def tick(self) -> None:
        """One physics tick: apply queued input, step the world, record, send the due output."""
        runner = self.scenario_runner
        if runner is not None and runner.next_us is not None and runner.next_us <= self.world.t_us:
            runner.step(self.world.t_us)
        faults = self.faults
        if faults.inp.delayed:
            t = self.world.t_us
            for data in faults.release("in", t):
                self._rx.append((data, self._last_sender, None, True))
        if faults.out.delayed:
            late = faults.release("out", self.world.t_us)
            if late:
                self._sendto_all(late)
        if self._rx:
            self._drain_input()
        w = self.world
        w.step()
        tw = self.truth_writer
        if tw is not None:
            tw.record(w.truth, w.imu, w.attitude, w.motor_command, w.armed, w.mode, w.mocap)
        link = self.link
        imu_before = link.last_imu_sent_us
        pkts = link.outputs()
        if pkts:
            self._send(pkts)
            anchor = self._anchor
            if anchor is not None and link.last_imu_sent_us != imu_before:
                # when this tick's HIGHRES_IMU left, on the simulated clock (paced runs)
                wall0, sim0, scale = anchor
                self.imu_sends.append((link.last_imu_sent_us, w.t_us,
                                       sim0 + (time.perf_counter() - wall0) * scale * 1e6))
        self.stats.ticks += 1

    async def advance(self, sim_seconds: float, *, batch_ticks: int | None = None) -> None:
        """Run ``sim_seconds`` of simulated time in lockstep, yielding between batches."""
        n = int(round(sim_seconds * 1e6 / self._tick_us))
        batch = batch_ticks or self.cfg.lockstep_batch_ticks
        tick = self.tick
        await asyncio.sleep(0)  # read what is already queued: applied at the first tick
        while n > 0:
            k = batch if n > batch else n
            for _ in range(k):
                tick()
            n -= k
            await asyncio.sleep(0)

    async def _run(self) -> None:
        try:
            if self.cfg.time_scale > 0.0:
                await self._run_paced(self.cfg.time_scale)
            else:
                await self._run_lockstep()
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("simulation loop failed")
            raise
        finally:
            self._done.set()

    def _finished(self) -> bool:
        return self._end_us is not None and self.world.t_us >= self._end_us

    async def _run_lockstep(self) -> None:
        batch = self.cfg.lockstep_batch_ticks
        tick = self.tick
        while not self._finished():
            for _ in range(batch):
                tick()
                if self._finished():
                    break
            await asyncio.sleep(0)

    async def _run_paced(self, scale: float) -> None:
        cfg = self.cfg
        tick_us = self._tick_us
        period = cfg.batch_s
        max_lag_us = int(cfg.max_lag_s * 1e6)
        max_batch = max(1, int(4 * period * scale * 1e6 / tick_us) + 1)
        clock = time.perf_counter
        wall0 = clock()
        sim0 = self.world.t_us
        self._anchor = (wall0, sim0, scale)
        tick = self.tick
        warned = False
        while not self._finished():
            target = sim0 + int((clock() - wall0) * scale * 1e6)
            lag = target - self.world.t_us
            if lag > max_lag_us:
                self.stats.pacing_slips += 1
                if not warned:
                    warned = True
                    log.warning(
                        "simulation cannot keep up with time_scale %.3g; re-anchoring "
                        "(counted in pacing_slips)", scale,
                    )
                wall0 = clock()
                sim0 = self.world.t_us
                self._anchor = (wall0, sim0, scale)
                target = sim0 + tick_us
            n = 0
            while self.world.t_us + tick_us <= target and n < max_batch:
                tick()
                n += 1
                if self._finished():
                    return
            # sleep until one batch period has passed or the next tick is due, whichever later
            next_wall = wall0 + (self.world.t_us + tick_us - sim0) / (scale * 1e6)
            delay = max(period, next_wall - clock()) if n == 0 else period
            await asyncio.sleep(min(delay, 0.05))

    # -- I/O ---------------------------------------------------------------------------

    def _on_readable(self) -> None:
        sock = self._sock
        if sock is None:
            return
        rx = self._rx
        st = self.stats
        stamped = self._kernel_stamps
        # realtime - perf_counter, read together: maps kernel receive stamps onto the anchor
        wall_off = time.time() - time.perf_counter() if stamped else 0.0
        while True:
            t_kernel = None
            try:
                if stamped:
                    data, anc, _, addr = sock.recvmsg(_RX_MAX_SIZE, _ANC_SIZE)
                    for level, kind, cdata in anc:
                        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS \
                                and len(cdata) >= 16:
                            sec, nsec = struct.unpack_from("qq", cdata)
                            t_kernel = sec + nsec * 1e-9 - wall_off
                else:
                    data, addr = sock.recvfrom(_RX_MAX_SIZE)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                # ICMP errors (e.g. ECONNREFUSED on some stacks) surface here: ignore.
                st.tx_errors += 1
                return
            if len(rx) >= _RX_QUEUE_MAX:
                st.input_queue_dropped += 1
                continue
            anchor = self._anchor
            if anchor is None:
                rx.append((data, addr, None, False))
            else:  # arrival on the simulated clock, through the pacing anchor: the kernel's
                # receive stamp where it gives one (the event loop may read it later)
                wall0, sim0, scale = anchor
                t_rx = time.perf_counter() if t_kernel is None else t_kernel
                rx.append((data, addr, sim0 + int((t_rx - wall0) * scale * 1e6), False))

    def _drain_input(self) -> None:
        rx = self._rx
        link = self.link
        faults = self.faults
        t = self.world.t_us
        while rx:
            data, addr, arrival, faulted = rx.popleft()
            if not faulted and faults.active("in"):
                for d in faults.process("in", [data], t):
                    self._receive_one(link, d, addr, arrival)
                continue
            self._receive_one(link, data, addr, arrival)

    def _receive_one(self, link: Any, data: bytes, addr: Any, arrival: int | None) -> None:
        try:
            replies, valid = link.receive(data, arrival)
        except Exception:  # noqa: BLE001 - defensive: never let input kill the sim
            self.stats.handler_errors += 1
            log.warning("unexpected error on input datagram", exc_info=True)
            return
        if (
            valid and addr is not None and self.cfg.mavlink.reply_to_last_sender
            and addr != self._last_sender
        ):
            self._last_sender = addr
            self._update_dests()
        if replies:
            self._send(replies)

    def _update_dests(self) -> None:
        dests = []
        if self._peer is not None:
            dests.append(self._peer)
        if self._last_sender is not None and self._last_sender != self._peer:
            dests.append(self._last_sender)
        self._dests = tuple(dests)

    def _send(self, pkts: list[bytes]) -> None:
        st = self.stats
        link = self.link
        if link.output_muted or link.rebooting:  # scripted link cut / FC booting
            st.tx_suppressed += len(pkts)
            return
        counts = st.tx_counts
        for p in pkts:
            key = (p[6], p[7] | (p[8] << 8) | (p[9] << 16))  # MAVLink2 header
            counts[key] = counts.get(key, 0) + 1
        if self.faults.active("out"):
            pkts = self.faults.process("out", pkts, self.world.t_us)
        self._sendto_all(pkts)

    def _sendto_all(self, pkts: list[bytes]) -> None:
        st = self.stats
        sock = self._sock
        if sock is None:
            return
        sendto = sock.sendto
        for dest in self._dests:
            for p in pkts:
                try:
                    sendto(p, dest)
                except (BlockingIOError, InterruptedError):
                    st.tx_dropped += 1
                    continue
                except OSError as exc:
                    st.tx_errors += 1
                    if exc.errno not in (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH):
                        if not self._send_warned:
                            self._send_warned = True
                            log.warning("UDP send to %s failed: %s (logged once)", dest, exc)
                    continue
                st.datagrams_tx += 1
                st.bytes_tx += len(p)

    def _close_socket(self) -> None:
        sock, self._sock = self._sock, None
        if sock is None:
            return
        if self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(sock.fileno())
        sock.close()

    # -- ground truth ------------------------------------------------------------------

    def _truth_metadata(self) -> dict[str, Any]:
        w = self.world
        cfg = self.cfg
        return {
            "seed": int(cfg.seed),
            "preset": cfg.vehicle.name,
            "physics_rate_hz": float(cfg.physics_rate_hz),
            "start_t_us": int(w.t_us),
            "unix_time_at_boot_us": int(self.link.telemetry.unix_time_at_boot_us),
            "true_lumped_parameters": w.lumped.to_mapping(),
            "lumped_latency_note": w.lumped_note,
            "disturbances": w.disturbances(),
            "sim": to_mapping(cfg),
        }

