"""Shared helpers of the companion link tests (no sim imports: the product stands alone)."""

from __future__ import annotations

import asyncio
from typing import Any

from dynest.companion.link import mavlink2 as M

GUARD_S = 30.0  # hang guard only; never a timing assertion


class Encoder:
    """Packs messages as an arbitrary component (a stand-in flight controller)."""

    def __init__(self, system_id: int = 1, component_id: int = 1) -> None:
        self.mav = M.MAVLink(None, srcSystem=system_id, srcComponent=component_id)

    def pack(self, msg: Any) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf


def imu(i: int) -> Any:
    """A HIGHRES_IMU whose time_usec identifies it."""
    return M.MAVLink_highres_imu_message(
        i, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0.0, 0.0, 0.0, 1013.0, 0.0, 0.0, 20.0, 0x3F, 0
    )


class Collector:
    """on_message target that records messages and resolves a future at a count or match."""

    def __init__(self) -> None:
        self.msgs: list[Any] = []
        self._waiters: list[tuple[Any, asyncio.Future[Any]]] = []

    def __call__(self, msg: Any) -> None:
        self.msgs.append(msg)
        for w in list(self._waiters):
            pred, fut = w
            if not fut.done() and pred(self):
                fut.set_result(None)
                self._waiters.remove(w)

    async def wait(self, pred: Any) -> None:
        if pred(self):
            return
        fut = asyncio.get_running_loop().create_future()
        self._waiters.append((pred, fut))
        await asyncio.wait_for(fut, GUARD_S)

    async def wait_count(self, n: int) -> None:
        await self.wait(lambda c: len(c.msgs) >= n)

    def of_type(self, name: str) -> list[Any]:
        return [m for m in self.msgs if m.get_type() == name]
