"""Scripted link faults between the vehicle and its peers (scenario ``link_fault``).

Applied by the endpoint to whole datagrams, outgoing (what the vehicle sends) and/or
incoming (what reaches it), while a fault is active:

- ``duplicate``: probability that a datagram is sent twice (back to back);
- ``reorder``: probability that a datagram is held back and sent after the next one;
- ``delay_s``: every datagram is held this long (simulated time) before it goes on;
- ``garbage``: probability, per datagram, of an extra datagram of random bytes (10-60 bytes,
  starting with a MAVLink2 magic byte half of the time, so it reaches the CRC check).

Randomness from a numpy Generator seeded from ``sim.seed`` apart from the world's streams
(adding a fault never changes the physics or sensor noise). Delays are on the simulated
clock, so lockstep runs stay deterministic.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

__all__ = ["FaultSpec", "LinkFaults"]

_BLOCK = 1024


@dataclass(frozen=True, slots=True)
class FaultSpec:
    duplicate: float = 0.0
    reorder: float = 0.0
    delay_s: float = 0.0
    garbage: float = 0.0

    def __post_init__(self) -> None:
        for name in ("duplicate", "reorder", "garbage"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
        if not 0.0 <= self.delay_s <= 60.0:
            raise ValueError(f"delay_s must be in [0, 60] s, got {self.delay_s!r}")

    @property
    def active(self) -> bool:
        return bool(self.duplicate or self.reorder or self.delay_s or self.garbage)


class _Direction:
    __slots__ = ("spec", "held", "delayed", "seq", "counts")

    def __init__(self) -> None:
        self.spec: FaultSpec | None = None
        self.held: list[bytes] = []  # reorder: waits for the next datagram
        self.delayed: list[tuple[int, int, bytes]] = []  # (release_us, seq, datagram)
        self.seq = 0
        self.counts = {"duplicated": 0, "reordered": 0, "delayed": 0, "garbage": 0}


class LinkFaults:
    """Fault state for both directions (see the module docstring)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._u: list[float] = []
        self._i = 0
        self.out = _Direction()
        self.inp = _Direction()

    def _rand(self) -> float:
        if self._i >= len(self._u):
            self._u = self._rng.random(_BLOCK).tolist()
            self._i = 0
        x = self._u[self._i]
        self._i += 1
        return x

    def _garbage(self) -> bytes:
        n = 10 + int(self._rand() * 51)
        data = bytes(self._rng.integers(0, 256, n, dtype=np.uint8).tolist())
        if self._rand() < 0.5:
            data = b"\xfd" + data[1:]
        return data

    def set(self, direction: str, spec: FaultSpec | None) -> None:
        """Start (spec) or end (None) faults on ``out``, ``in`` or ``both``."""
        for d in self._dirs(direction):
            d.spec = spec if spec is not None and spec.active else None

    def _dirs(self, direction: str) -> list[_Direction]:
        if direction == "out":
            return [self.out]
        if direction == "in":
            return [self.inp]
        if direction == "both":
            return [self.out, self.inp]
        raise ValueError(f"direction must be 'out', 'in' or 'both', got {direction!r}")

    def active(self, direction: str) -> bool:
        d = self.out if direction == "out" else self.inp
        return d.spec is not None or bool(d.held) or bool(d.delayed)

    def process(self, direction: str, items: list[bytes], t_us: int) -> list[bytes]:
        """Datagrams to pass on now out of ``items`` (the rest are held or delayed)."""
        d = self.out if direction == "out" else self.inp
        spec = d.spec
        if spec is None:
            if d.held:  # a fault just ended: let the held datagram go
                items = [*items, *d.held]
                d.held.clear()
            return items
        rnd = self._rand
        out: list[bytes] = []
        for p in items:
            if spec.garbage and rnd() < spec.garbage:
                out.append(self._garbage())
                d.counts["garbage"] += 1
            if spec.reorder and not d.held and rnd() < spec.reorder:
                d.held.append(p)
                d.counts["reordered"] += 1
                continue
            out.append(p)
            if spec.duplicate and rnd() < spec.duplicate:
                out.append(p)
                d.counts["duplicated"] += 1
            if d.held:
                out.extend(d.held)
                d.held.clear()
        if spec.delay_s and out:
            release = t_us + int(round(spec.delay_s * 1e6))
            for p in out:
                d.seq += 1
                heapq.heappush(d.delayed, (release, d.seq, p))
            d.counts["delayed"] += len(out)
            return []
        return out

    def release(self, direction: str, t_us: int) -> list[bytes]:
        """Delayed datagrams due at ``t_us``."""
        d = self.out if direction == "out" else self.inp
        q = d.delayed
        out: list[bytes] = []
        while q and q[0][0] <= t_us:
            out.append(heapq.heappop(q)[2])
        return out

    def counts(self) -> dict[str, dict[str, int]]:
        return {"out": dict(self.out.counts), "in": dict(self.inp.counts)}
