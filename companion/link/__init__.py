"""MAVLink links of the companion service: one small async interface over UDP, TCP,
serial, tlog replay and in-memory pairs (pymavlink is the codec only).

::

    link = open_link("udpin:0.0.0.0:14550", system_id=1)
    link.taps.append(recorder.record)
    await link.start(on_message)          # on_message(msg) for every good message
    link.send(heartbeat_message())         # never blocks; False when dropped
    await link.close()

Endpoint strings, as pymavlink / MAVProxy spell them:

- ``udpin:HOST:PORT`` (``udp:`` is the same): bind; replies go to the last sender of
  valid MAVLink. ``udpout:HOST:PORT``: send there from an ephemeral port. IPv6 hosts in
  brackets (``udpin:[::1]:14550``). Options ``rcvbuf``, ``sndbuf``.
- ``tcp:HOST:PORT``: client, reconnecting with backoff. Options ``reconnect_min_s``,
  ``reconnect_max_s``, ``max_write_buffer``.
- ``/dev/ttyACM0``, ``/dev/ttyUSB0:921600`` (or ``,921600``), ``serial:/dev/ttyS1:57600``:
  needs pyserial (extra ``serial``). Options ``baud``, ``tx_queue``, ``reopen_s``.
- ``tlog:PATH`` or ``PATH.tlog``: replay. Options ``paced``, ``speed``, ``batch``.
  Signing does not apply to a replay (the recorded signatures' timestamps are stale).

``open_link`` also takes ``clock`` (signing timestamps; default ``time.time``).
"""

from __future__ import annotations

import inspect
from typing import Any

from dynest.companion.errors import ConfigError
from dynest.companion.link.base import (
    DEFAULT_COMPONENT_ID,
    Link,
    LinkStats,
    SigningConfig,
    heartbeat_message,
    load_signing_key,
    mavlink2,
)
from dynest.companion.link.memory import MemoryLink, memory_pair
from dynest.companion.link.serial import SerialLink
from dynest.companion.link.tcp import TcpLink
from dynest.companion.link.tlog import TlogLink
from dynest.companion.link.udp import UdpLink

__all__ = [
    "Link",
    "LinkStats",
    "SigningConfig",
    "open_link",
    "parse_endpoint",
    "memory_pair",
    "heartbeat_message",
    "load_signing_key",
    "mavlink2",
    "DEFAULT_COMPONENT_ID",
    "UdpLink",
    "TcpLink",
    "SerialLink",
    "TlogLink",
    "MemoryLink",
]


def _host_port(spec: str, rest: str) -> tuple[str, int]:
    if rest.startswith("["):
        host, sep, tail = rest[1:].partition("]")
        if not sep or not tail.startswith(":"):
            raise ConfigError(f"endpoint {spec!r}: expected [IPV6]:PORT")
        port_s = tail[1:]
    else:
        host, sep, port_s = rest.rpartition(":")
        if not sep:
            raise ConfigError(f"endpoint {spec!r}: expected HOST:PORT")
    if not host:
        raise ConfigError(f"endpoint {spec!r}: missing host")
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"endpoint {spec!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"endpoint {spec!r}: port {port} out of range 0..65535")
    return host, port


def _serial(spec: str, rest: str) -> tuple[str, int | None]:
    device, baud_s = rest, ""
    for sep in (",", ":"):
        head, found, tail = rest.rpartition(sep)
        if found and tail.isdigit() and head:
            device, baud_s = head, tail
            break
    if not device:
        raise ConfigError(f"endpoint {spec!r}: missing serial device")
    return device, (int(baud_s) if baud_s else None)


def parse_endpoint(spec: str) -> tuple[str, dict[str, Any]]:
    """``spec`` -> (kind, constructor arguments); ConfigError naming what is wrong."""
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(f"endpoint {spec!r}: empty endpoint string")
    spec = spec.strip()
    scheme, sep, rest = spec.partition(":")
    scheme_l = scheme.lower()
    if sep and scheme_l in ("udpin", "udp"):
        host, port = _host_port(spec, rest)
        return "udp", {"host": host, "port": port, "mode": "in"}
    if sep and scheme_l == "udpout":
        host, port = _host_port(spec, rest)
        if port == 0:
            raise ConfigError(f"endpoint {spec!r}: udpout needs a destination port")
        return "udp", {"host": host, "port": port, "mode": "out"}
    if sep and scheme_l == "tcp":
        host, port = _host_port(spec, rest)
        if port == 0:
            raise ConfigError(f"endpoint {spec!r}: tcp needs a port")
        return "tcp", {"host": host, "port": port}
    if sep and scheme_l == "tlog":
        if not rest:
            raise ConfigError(f"endpoint {spec!r}: missing tlog path")
        return "tlog", {"path": rest}
    if sep and scheme_l == "serial":
        device, baud = _serial(spec, rest)
        return "serial", {"device": device, **({"baud": baud} if baud else {})}
    if spec.lower().endswith(".tlog"):
        return "tlog", {"path": spec}
    if spec.startswith("/dev/") or spec.upper().startswith("COM"):
        device, baud = _serial(spec, spec)
        return "serial", {"device": device, **({"baud": baud} if baud else {})}
    if sep and scheme_l in ("tcpin", "udpbcast", "mcast", "wsserver", "ws"):
        raise ConfigError(f"endpoint {spec!r}: {scheme_l}: is not supported by dynest")
    raise ConfigError(
        f"endpoint {spec!r}: unknown form; use udpin:HOST:PORT, udpout:HOST:PORT, "
        "tcp:HOST:PORT, /dev/ttyXXX[:BAUD], serial:DEV[:BAUD], tlog:PATH or PATH.tlog"
    )


_KINDS: dict[str, type[Link]] = {
    "udp": UdpLink,
    "tcp": TcpLink,
    "serial": SerialLink,
    "tlog": TlogLink,
}
_COMMON = {"system_id", "component_id", "signing", "clock"}


def open_link(
    spec: str,
    *,
    system_id: int,
    component_id: int = DEFAULT_COMPONENT_ID,
    signing: SigningConfig | None = None,
    **options: Any,
) -> Link:
    """A not yet started link for the endpoint string ``spec`` (see the module docstring)."""
    kind, args = parse_endpoint(spec)
    cls = _KINDS[kind]
    params = inspect.signature(cls.__init__).parameters
    allowed = {p for p in params if p not in ("self", "name", "kw")} - set(args)
    allowed |= {"clock"}
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ConfigError(
            f"endpoint {spec!r}: unknown option(s) {unknown} for a {kind} link; "
            f"valid are {sorted(allowed - _COMMON)}"
        )
    if kind == "tlog":
        signing = None
    try:
        return cls(
            spec, system_id=system_id, component_id=component_id, signing=signing,
            **args, **options,
        )
    except TypeError as exc:  # pragma: no cover - guarded by the option check above
        raise ConfigError(f"endpoint {spec!r}: {exc}") from exc

