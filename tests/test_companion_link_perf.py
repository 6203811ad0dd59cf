"""The receive-cost measurement tool runs and accounts for every packet (no timing asserted)."""

from __future__ import annotations

from dynest.companion.link.perf import MIX_HZ, input_mix, measure_rx_cost


def test_input_mix_rates():
    pk = input_mix(0.1)
    assert len(pk) == sum(int(0.1 * hz) for hz in MIX_HZ.values())


def test_measure_rx_cost_accounts_for_every_packet():
    res = measure_rx_cost(0.2, batch=50, record=True)
    st = res["stats"]
    assert res["packets"] == st["packets_rx"] == st["datagrams_rx"] == 510
    errors = ("bad_crc", "malformed", "unknown_msgid", "duplicates", "truncated", "tap_errors")
    assert all(st[k] == 0 for k in errors)
    assert res["rx_us_per_packet_median"] > 0 and res["core_share_at_mix_rate"] > 0
