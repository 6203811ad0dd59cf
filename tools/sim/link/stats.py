"""Counters of the simulated vehicle's MAVLink endpoint (everything odd is counted, not raised)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["LinkStats"]


@dataclass(slots=True)
class LinkStats:
    # input
    datagrams_rx: int = 0
    bytes_rx: int = 0
    messages_rx: int = 0
    bad_packets_rx: int = 0  # CRC errors, bad prefix/length, undecodable
    truncated_rx: int = 0  # datagrams ending in an incomplete packet
    unknown_msgid_rx: int = 0
    mavlink1_rx: int = 0  # accepted like ArduPilot, same checks as MAVLink2; counted
    wrong_target_rx: int = 0  # target system/component not ours
    own_echo_rx: int = 0  # packets with our own system + component id
    ignored_rx: int = 0  # valid messages the vehicle has no use for
    invalid_setpoints_rx: int = 0  # NaN/inf fields, zero quaternion, partial masks, ...
    unsupported_frame_rx: int = 0
    commands_rx: int = 0
    commands_unsupported: int = 0
    commands_rejected: int = 0  # answered DENIED / FAILED / TEMPORARILY_REJECTED
    setpoints_applied: int = 0  # taken by the FC
    setpoints_refused: int = 0  # wrong mode, not supported by the personality, FC refusal
    external_positions_applied: int = 0
    external_positions_dropped: int = 0  # refused by the personality (frames, VISO_TYPE, ...)
    param_requests_rx: int = 0
    params_set: int = 0
    rx_suppressed: int = 0  # input lost to a scripted link cut / FC reboot
    tx_suppressed: int = 0  # output lost to a scripted link cut / heartbeat loss / reboot
    timesync_requests_rx: int = 0
    timesync_responses_rx: int = 0
    timesync_rtt_us_last: float | None = None  # in simulated time
    input_queue_dropped: int = 0
    handler_errors: int = 0  # exceptions inside a handler (bug or absurd input): logged once
    # output
    datagrams_tx: int = 0
    bytes_tx: int = 0
    tx_dropped: int = 0  # transport buffer full
    tx_errors: int = 0  # OSError from the socket
    # (source component id, message id) -> packets produced (whether or not a destination
    # was known yet)
    tx_counts: dict[tuple[int, int], int] = field(default_factory=dict)
    autopilot_component_id: int = 1
    rx_by_name: dict[str, int] = field(default_factory=dict)
    # pacing
    ticks: int = 0
    pacing_slips: int = 0  # times the sim fell too far behind real time and re-anchored

    def tx_by_name(self) -> dict[str, int]:
        """``NAME`` for the autopilot component, ``NAME[component]`` for the others."""
        from dynest.tools.sim.link.vehicle_link import msg_name

        out: dict[str, int] = {}
        for (comp, mid), n in sorted(self.tx_counts.items(), key=lambda kv: (kv[0][1], kv[0][0])):
            name = msg_name(mid)
            if comp != self.autopilot_component_id:
                name = f"{name}[{comp}]"
            out[name] = n
        return out

    @property
    def messages_tx(self) -> int:
        return sum(self.tx_counts.values())

    def as_dict(self) -> dict[str, Any]:
        """Plain, JSON/YAML-ready counters (``tx_by_name`` instead of the raw tuple keys)."""
        d = asdict(self)
        del d["tx_counts"]
        d["tx_by_name"] = self.tx_by_name()
        d["messages_tx"] = self.messages_tx
        return d
