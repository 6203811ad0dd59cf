"""The parameter protocol: PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET -> PARAM_VALUE.

The table is the personality's (:attr:`Personality.params`); values are kept as floats with
their MAV_PARAM_TYPE. On the wire:

- ArduPilot (and loopback) put every value in ``param_value`` as a float *value*
  (``AP_Param`` casts ints: 3 -> 3.0), PARAM_SET values are rounded for integer types.
- PX4 sends INT32 parameters *bytewise*: the int32's four bytes reinterpreted as the float
  field (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), and decodes PARAM_SET the same way.

Every PARAM_SET of a known name is answered with PARAM_VALUE (the value now held); a name
the table does not have gets no PARAM_VALUE (as on both autopilots) and a STATUSTEXT.
Integer parameters are clamped to their type's range.
"""

from __future__ import annotations

import math
import struct
from typing import Any

from dynest.tools.sim.link.codec import mavlink2 as M

__all__ = ["ParamStore", "encode_value", "decode_value"]

_INT_RANGE = {
    M.MAV_PARAM_TYPE_UINT8: (0, 255),
    M.MAV_PARAM_TYPE_INT8: (-128, 127),
    M.MAV_PARAM_TYPE_UINT16: (0, 65535),
    M.MAV_PARAM_TYPE_INT16: (-32768, 32767),
    M.MAV_PARAM_TYPE_UINT32: (0, 4294967295),
    M.MAV_PARAM_TYPE_INT32: (-2147483648, 2147483647),
}


def _is_int(ptype: int) -> bool:
    return ptype in _INT_RANGE


def encode_value(value: float, ptype: int, *, bytewise: bool) -> float:
    """The float that goes into PARAM_VALUE.param_value."""
    if bytewise and _is_int(ptype):
        iv = int(value)
        fmt = "<I" if ptype in (M.MAV_PARAM_TYPE_UINT32,) else "<i"
        if ptype in (M.MAV_PARAM_TYPE_UINT8, M.MAV_PARAM_TYPE_UINT16):
            fmt = "<I"
        return struct.unpack("<f", struct.pack(fmt, iv))[0]
    return float(value)


def decode_value(raw: float, ptype: int, *, bytewise: bool) -> float:
    """PARAM_SET.param_value -> the parameter's value (NaN if it is not a number)."""
    if bytewise and _is_int(ptype):
        b = struct.pack("<f", raw)
        signed = ptype in (M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_INT16,
                           M.MAV_PARAM_TYPE_INT32)
        return float(struct.unpack("<i" if signed else "<I", b)[0])
    return float(raw)


class ParamStore:
    """Name -> (value, MAV_PARAM_TYPE), in table order (the PARAM_VALUE index)."""

    def __init__(self, table: dict[str, tuple[float, int]], *, bytewise: bool,
                 live: dict[str, Any] | None = None) -> None:
        self._values = {k: float(v) for k, (v, _) in table.items()}
        self._types = {k: int(t) for k, (_, t) in table.items()}
        self._names = list(table)
        self.bytewise = bytewise
        self._live = live or {}  # name -> zero-argument callable (read-only, e.g. hover)

    def __contains__(self, name: str) -> bool:
        return name in self._values

    def __len__(self) -> int:
        return len(self._names)

    @property
    def names(self) -> list[str]:
        return list(self._names)

    def get(self, name: str, default: float | None = None) -> float | None:
        f = self._live.get(name)
        if f is not None:
            return float(f())
        return self._values.get(name, default)

    def type_of(self, name: str) -> int:
        return self._types[name]

    def index_of(self, name: str) -> int:
        return self._names.index(name)

    def name_at(self, index: int) -> str | None:
        return self._names[index] if 0 <= index < len(self._names) else None

    def as_dict(self) -> dict[str, float]:
        return {n: self.get(n) for n in self._names}  # type: ignore[misc]

    def coerce(self, name: str, value: float) -> float:
        """The value the parameter would hold (ints rounded and clamped); ValueError if
        not a finite number."""
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"{name}: value must be finite, got {value!r}")
        rng = _INT_RANGE.get(self._types[name])
        if rng is not None:
            v = float(min(max(int(round(v)), rng[0]), rng[1]))
        return v

    def set(self, name: str, value: float) -> tuple[float, float]:
        """Set ``name``; returns (old, new). KeyError for an unknown name."""
        if name not in self._values:
            raise KeyError(name)
        old = self.get(name)
        new = self.coerce(name, value)
        self._values[name] = new
        return old, new  # type: ignore[return-value]

    def wire_value(self, name: str) -> float:
        return encode_value(self.get(name), self._types[name], bytewise=self.bytewise)

    def decode_set(self, name: str, raw: float) -> float:
        return decode_value(raw, self._types[name], bytewise=self.bytewise)
