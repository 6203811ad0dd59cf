"""``dynest run``: the asyncio companion daemon around :class:`~dynest.companion.core.ServiceCore`.

One event loop, no threads of its own (a serial link has its reader thread inside the link)::

    link --on_message--> ServiceCore.handle --(dest, msg)--> link.send / accel link
      \\-- taps --> TlogRecorder (everything received and sent)
    every 0.1 s: ServiceCore.poll (heartbeat, requests, link loss), systemd WATCHDOG=1,
    every status_interval_s: one status line on stderr and in systemd's STATUS=

The message callback runs synchronously in the link's reader, so an IMU sample goes
through decode, both filters and (when due) publishing without a queue or a task switch.
READY=1 is sent when the flight controller's streams flow; WATCHDOG=1 only from the
periodic task of this loop, so a stalled loop gets the service restarted. SIGTERM and
SIGINT stop it: STOPPING=1, the recorder flushed and closed, exit status 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import sys
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dynest.companion.core import ServiceCore
from dynest.companion.errors import ConfigError, DynestError
from dynest.companion.settings import ServiceSettings, load_service_config
from dynest.filters.config import FilterConfig

__all__ = ["Service", "run_service", "configure_logging"]

log = logging.getLogger("dynest.service")

_POLL_S = 0.1
_IMU_IDS = frozenset((105, 26, 27))  # HIGHRES_IMU, SCALED_IMU, RAW_IMU


def configure_logging(level: str = "INFO") -> None:
    """Levels and one line per record on stderr (journald keeps it under systemd)."""
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO), stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


class Service:
    """The daemon: a link, the core, an optional recorder and systemd notifier."""

    def __init__(
        self,
        settings: ServiceSettings,
        filters: FilterConfig,
        *,
        link: Any = None,
        accel_link: Any = None,
        core: ServiceCore | None = None,
        recorder: Any = None,
        notifier: Any = None,
        clock: Callable[[], float] = time.monotonic,
        stats_out: str | Path | None = None,
        poll_interval_s: float | None = _POLL_S,
    ) -> None:
        self.settings = settings
        self.stats_out = None if stats_out is None else Path(stats_out)
        # None: the owner calls poll_once() (lockstep tests on simulated time)
        self.poll_interval_s = poll_interval_s
        self.clock = clock
        self.core = core if core is not None else ServiceCore(settings, filters, clock=clock)
        self.link = link if link is not None else self._open_link(settings.link.endpoint)
        self.accel_link = accel_link
        if self.accel_link is None and settings.publish.accel_endpoint:
            self.accel_link = self._open_link(settings.publish.accel_endpoint)
        self.recorder = recorder
        self.notifier = notifier
        self.tick_us: deque[float] = deque(maxlen=5000)  # core.handle time of IMU messages
        self._ready_sent = False
        self._next_status = 0.0
        self._stop = asyncio.Event()
        self.sent = 0
        self.send_dropped = 0
        # what `dynest ctl` talks to (companion/control.py); the core by default
        self.controller: Any = self.core
        self.control: Any = None

    def _open_link(self, endpoint: str) -> Any:
        from dynest.companion.link import SigningConfig, open_link

        ls = self.settings.link
        sig = None
        if ls.signing.enabled:
            sig = SigningConfig(key_file=ls.signing.key_file, link_id=ls.signing.link_id,
                                allow_unsigned=ls.signing.allow_unsigned)
        return open_link(endpoint, system_id=ls.system_id, component_id=ls.component_id,
                         signing=sig)

    # -- data path ---------------------------------------------------------------------
    def _on_message(self, msg: Any) -> None:
        core = self.core
        running = core.estimator is not None
        t0 = time.perf_counter()
        out = core.handle(msg, self.clock())
        if running and msg.get_msgId() in _IMU_IDS:  # not the tick that builds the filters
            self.tick_us.append((time.perf_counter() - t0) * 1e6)
        if out:
            self._send(out)

    def _send(self, out: list[tuple[str, Any]]) -> None:
        link, acc = self.link, self.accel_link
        for dest, m in out:
            target = acc if dest == "accel" and acc is not None else link
            try:
                ok = target.send(m)
            except Exception:  # noqa: BLE001 - a send failure must not stop the daemon
                ok = False
                log.warning("send of %s failed", m.get_type(), exc_info=True)
            if ok is False:
                self.send_dropped += 1
            else:
                self.sent += 1

    # -- lifecycle ---------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    async def run(self) -> None:
        """Until :meth:`stop` (or SIGTERM via :func:`run_service`), or the link ends."""
        if self.recorder is not None:
            self.link.taps.append(self.recorder.record)
        await self.link.start(self._on_message)
        if self.accel_link is not None:
            if self.recorder is not None:
                self.accel_link.taps.append(self.recorder.record)
            await self.accel_link.start(lambda m: None)
        log.info("listening on %s as system %d component %d", self.link.name,
                 self.settings.link.system_id, self.settings.link.component_id)
        try:
            await self._start_control()
            await self._periodic()
        finally:
            # an identification in progress is aborted: its hold and parameter restores
            # go out before the link closes
            with contextlib.suppress(Exception):
                self._send(self.core.shutdown(self.clock()))
            if self.notifier is not None:
                self.notifier.stopping()
            if self.control is not None:
                await self.control.close()
            log.info("stopping: %s", self.status_line())
            if self.stats_out is not None:
                self._write_stats()
            for lk in (self.accel_link, self.link):
                if lk is not None:
                    with contextlib.suppress(Exception):
                        await lk.close()
            if self.recorder is not None:
                self.recorder.close()

    async def _start_control(self) -> None:
        c = self.settings.control
        if c.enabled:
            from dynest.companion.control import ControlServer

            self.control = ControlServer(c.socket, lambda: self.controller)
            await self.control.start()

    def poll_once(self) -> None:
        """The periodic work: core.poll, systemd READY / WATCHDOG, the status line."""
        core = self.core
        out = core.poll(self.clock())
        if out:
            self._send(out)
        self._run_jobs()
        n = self.notifier
        if n is not None:
            if core.ready and not self._ready_sent:
                self._ready_sent = True
                n.ready()
            n.watchdog()
        now = self.clock()
        if now >= self._next_status:
            self._next_status = now + self.settings.status_interval_s
            line = self.status_line()
            log.info("status: %s", line)
            if n is not None:
                n.status(line[:200])

    def _run_jobs(self) -> None:
        """The identification's jobs (classifying a record takes ~0.1-1 s of CPU): in a
        worker thread, so that the event loop keeps streaming setpoints and odometry; inline
        when the owner drives the service on simulated time (``poll_interval_s`` None)."""
        ident = self.core.ident
        if ident is None:
            return
        for job in ident.take_jobs():
            if self.poll_interval_s is None:
                try:
                    result = job.fn()
                except Exception as exc:  # noqa: BLE001 - reported as the loop's failure
                    result = exc
                self._send(self.core.to_fc(ident.job_done(self.clock(), job.id, result)))
                continue
            fut = asyncio.get_running_loop().run_in_executor(None, job.fn)

            def done(f, job_id=job.id) -> None:
                result = f.exception() if f.exception() is not None else f.result()
                self._send(self.core.to_fc(ident.job_done(self.clock(), job_id, result)))

            fut.add_done_callback(done)

    async def _periodic(self) -> None:
        self._next_status = self.clock() + self.settings.status_interval_s
        done = self.link.done
        stop = asyncio.ensure_future(self._stop.wait())
        ended = asyncio.ensure_future(done.wait())
        try:
            while not self._stop.is_set() and not done.is_set():
                if self.poll_interval_s is not None:
                    self.poll_once()
                await asyncio.wait({stop, ended}, timeout=self.poll_interval_s,
                                   return_when=asyncio.FIRST_COMPLETED)
        finally:
            for f in (stop, ended):
                f.cancel()

    def summary(self) -> dict[str, Any]:
        """Counters for monitoring and benchmarks (``dynest run --stats-out``)."""
        core = self.core
        s = sorted(self.tick_us)
        st = getattr(self.link, "stats", None)
        return {
            "health": core.health(),
            "rx_counts": dict(core.rx_counts),
            "counters": dict(core.counters),
            "published": dict(core.published),
            "reset_counter": core.reset_counter,
            "estimator_rate_hz": core.estimator_rate_hz,
            "decoder_rejected": dict(core.decoder.rejected) if core.decoder else {},
            "filter_rejections": dict(core.estimator.rejections) if core.estimator else {},
            "streams": dict(core.streams.results) if core.streams else {},
            "link": st.as_dict() if hasattr(st, "as_dict") else {},
            "sent": self.sent,
            "send_dropped": self.send_dropped,
            "tick_us_p50": s[len(s) // 2] if s else None,
            "tick_us_p99": s[int(0.99 * (len(s) - 1))] if s else None,
        }

    def _write_stats(self) -> None:
        import json

        try:
            tmp = self.stats_out.with_name(self.stats_out.name + ".tmp")
            tmp.write_text(json.dumps(self.summary(), sort_keys=True, default=str))
            tmp.replace(self.stats_out)
        except OSError as exc:
            log.error("cannot write %s: %s", self.stats_out, exc)

    def status_line(self) -> str:
        parts = [self.core.status_line()]
        if self.tick_us:
            s = sorted(self.tick_us)
            parts.append(f"tick p50 {s[len(s) // 2]:.0f}us p99 {s[int(0.99 * (len(s) - 1))]:.0f}us")
        st = getattr(self.link, "stats", None)
        if st is not None:
            d = st.as_dict() if hasattr(st, "as_dict") else {}
            bad = {k: v for k, v in d.items() if v and k in (
                "bad_crc", "malformed", "unknown_msgid", "duplicates", "truncated",
                "unsigned_rejected", "bad_signature", "tx_dropped")}
            if bad:
                parts.append("link " + ",".join(f"{k}={v}" for k, v in sorted(bad.items())))
        return " | ".join(parts)


def _notifier():
    from dynest.companion.systemd import Notifier

    return Notifier()


def _recorder(settings: ServiceSettings):
    from dynest.companion.recorder import TlogRecorder

    r = settings.record
    if not r.enabled:
        return None
    try:
        Path(r.directory).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"service.record.directory: cannot create {r.directory}: "
                          f"{exc.strerror or exc}") from exc
    return TlogRecorder(r.directory, max_bytes=r.max_bytes, max_files=r.max_files)


async def _run_async(service: Service) -> None:
    loop = asyncio.get_running_loop()
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, service.stop)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread
            pass
    try:
        await service.run()
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)


def resolve_directories(settings: ServiceSettings, env: Any) -> ServiceSettings:
    """Relative paths under systemd: the parameters file and the journal in
    ``$STATE_DIRECTORY``, the tlogs in ``$LOGS_DIRECTORY``, the control socket in
    ``$RUNTIME_DIRECTORY`` (else ``$STATE_DIRECTORY``) (the unit's StateDirectory= /
    LogsDirectory= / RuntimeDirectory=); elsewhere they are relative to the working directory."""
    import dataclasses

    state, logs = env.get("STATE_DIRECTORY"), env.get("LOGS_DIRECTORY")
    if state and not Path(settings.parameters_file).is_absolute():
        settings = dataclasses.replace(
            settings, parameters_file=str(Path(state.split(":")[0]) / settings.parameters_file))
    if state and not Path(settings.journal_file).is_absolute():
        settings = dataclasses.replace(
            settings, journal_file=str(Path(state.split(":")[0]) / settings.journal_file))
    run_dir = env.get("RUNTIME_DIRECTORY") or state
    if run_dir and not Path(settings.control.socket).is_absolute():
        ctl = dataclasses.replace(settings.control, socket=str(
            Path(run_dir.split(":")[0]) / settings.control.socket))
        settings = dataclasses.replace(settings, control=ctl)
    if logs and not Path(settings.record.directory).is_absolute():
        rec = dataclasses.replace(settings.record, directory=str(
            Path(logs.split(":")[0]) / Path(settings.record.directory).name))
        settings = dataclasses.replace(settings, record=rec)
    return settings


def run_service(config_path: str | Path | None, *, parameters: str | None = None,
                endpoint: str | None = None, log_level: str = "INFO",
                stats_out: str | None = None) -> int:
    """Blocking entry point of ``dynest run``; returns the exit status. Configuration and
    parameter-file errors raise :class:`DynestError` before anything is opened."""
    import dataclasses

    settings, filters = load_service_config(config_path)
    settings = resolve_directories(settings, os.environ)
    if parameters is not None:
        settings = dataclasses.replace(settings, parameters_file=parameters)
    if endpoint is not None:
        settings = dataclasses.replace(
            settings, link=dataclasses.replace(settings.link, endpoint=endpoint))
    configure_logging(log_level)
    core = ServiceCore(settings, filters)  # a corrupt parameters file stops us here
    from dynest.companion.journal import ParamJournal

    # autopilot parameters an identification changed, restored even after a crash
    core.journal = ParamJournal(settings.journal_file)
    recorder = _recorder(settings)
    try:
        service = Service(settings, filters, core=core, recorder=recorder,
                          notifier=_notifier(), stats_out=stats_out)
    except DynestError:
        if recorder is not None:
            recorder.close()
        raise
    asyncio.run(_run_async(service))
    return 0
