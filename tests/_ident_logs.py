"""Tlogs of simulated flights in which the service identified (lockstep, no sockets).

:class:`RecordingLoop` is the service harness's :class:`CoreLoop` with a tlog tap, as
``dynest run``'s recorder writes it (``companion/recorder.py``): every packet from the vehicle
before the service handles it, every packet the service sends as it goes out, each an 8-byte
big-endian stamp (microseconds since the epoch: the service's clock here) and the raw packet.
"""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

from _service_harness import CoreLoop, sim_config

UNIX0_US = 1_700_000_000_000_000
_STAMP = struct.Struct(">Q")


class RecordingLoop(CoreLoop):
    """CoreLoop whose packets in and out go to ``self.tlog`` (bytes) in the order they pass."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.tlog = bytearray()

    def _stamp(self) -> bytes:
        return _STAMP.pack(UNIX0_US + int(round(self.now() * 1e6)))

    def deliver(self, pkts: list[bytes]) -> None:
        for pkt in pkts:
            self.tlog += self._stamp() + pkt
            for m in self._parse(pkt):
                self.send(self.core.handle(m))

    def send(self, out) -> None:
        for dest, msg in out:
            if dest != "fc":
                self.accel_out.append(msg)
                continue
            self.sent_count += 1
            raw = msg.pack(self.enc)
            self.tlog += self._stamp() + raw
            if self.keep:
                self.to_vehicle.append(msg)
                self.sent_at.append(self._offset_s + self.world.t_us * 1e-6)
            replies, _ = self.vlink.receive(raw)
            self.deliver(replies)

    def write(self, path: Path) -> Path:
        path.write_bytes(bytes(self.tlog))
        return path


def identified_flight(tmp_path: Path, loops=("roll",), personality: str = "loopback",
                      seed: int = 3, limit_s: float = 60.0) -> RecordingLoop:
    """A calm hover, the service's identification of ``loops``, the hand-back; the loop (its
    ``core.ident`` holds the in-flight outcomes, ``tlog`` the recording)."""
    cfg = sim_config(calm=True, seed=seed)
    cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink,
                                                               personality=personality))
    svc = {"profile": personality, "parameters_file": str(tmp_path / "parameters.yaml"),
           "identification": {"loops": list(loops)}}
    loop = RecordingLoop(cfg, svc, keep=False)
    loop.run(3.0)
    ok, reason = loop.core.request_identification("test")
    assert ok, reason
    loop.send(loop.core.poll())
    t_end = loop.now() + limit_s
    while loop.core.ident.state not in ("done", "aborted") and loop.now() < t_end:
        loop.run(0.05)
    loop.run(1.0)
    return loop
