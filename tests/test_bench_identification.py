"""``dynest bench identification``: a tiny run returns the figures, sane and JSON-able."""

from __future__ import annotations

import json
import math

import pytest

from dynest.companion.errors import InputError
from dynest.tools.bench.identification import bench_identification, format_report
from dynest.tools.cli import build_parser

KEYS = ("j_within_1_10_fraction", "j_mean", "j_max", "cycles_to_steady_median",
        "inference_ms", "classes_soiptd", "classes_foiptd", "n", "refused", "noise", "seed",
        "errors", "refusal_reasons", "foiptd_note", "seconds_to_steady_median",
        "identify_wall_s_median", "agreement_median", "conflict_median", "conflict_p90",
        "fallback_class_used", "noise_estimate_median", "cycles_used_min",
        "j_above_1_10_with_full_agreement", "j_above_1_10_with_partial_agreement")


@pytest.fixture(scope="module")
def cli_out():
    """One tiny CLI run (3 SOIPTD processes, 1 lateral) shared by the tests of this file:
    its stdout must be exactly one JSON object."""
    import contextlib
    import io

    from dynest.tools.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(io.StringIO()):
        rc = main(["bench", "identification", "--n", "3", "--lateral-n", "1", "--no-vehicles",
                   "--seed", "1", "--json"])
    assert rc == 0
    return json.loads(buf.getvalue())


@pytest.fixture(scope="module")
def small(cli_out):
    return {k: v for k, v in cli_out.items() if k != "lateral"}


def test_small_run_returns_the_keys_with_sane_values(small):
    r = small  # (no wall-clock assertion: speed is the benchmark's to report)
    for key in KEYS:
        assert key in r, key
    assert r["n"] == 3 and r["seed"] == 1 and r["noise"] == 0.02
    assert r["classes_soiptd"] == 6 and r["classes_foiptd"] == 9
    assert "cascade" in r["foiptd_note"]
    assert r["identified"] + r["refused"] == 3
    assert sum(r["refusal_reasons"].values()) == r["refused"]
    assert 0.0 <= r["j_within_1_10_fraction"] <= 1.0
    assert r["j_within_1_10_fraction"] <= 1.0 - r["refused"] / 3 + 1e-12  # refusals fail
    if r["identified"]:
        assert 1.0 <= r["j_mean"] <= r["j_max"]
        assert 1 <= r["cycles_to_steady_median"] <= 20
        assert 0.0 < r["inference_ms"] < 50.0
        assert 0.0 < r["seconds_to_steady_median"] < 30.0
        for name in ("K", "T_prop", "T_drag", "tau", "gain_at_w0"):
            s = r["errors"][name]
            assert 0.0 <= s["median_abs"] <= s["p90_abs"] <= s["max_abs"]
        assert r["errors"]["gain_at_w0"]["max_abs"] < 0.1
        # confidence figures: a refusal happens at conflict >= 0.5, so identified ones are below
        assert 0.0 <= r["agreement_median"] <= 1.0
        assert 0.0 <= r["conflict_median"] <= r["conflict_p90"] < 0.5
        assert 0.01 < r["noise_estimate_median"] < 0.03  # 2 sigma = 2 % simulated
        assert (r["j_above_1_10_with_full_agreement"] + r["j_above_1_10_with_partial_agreement"]
                == round(r["identified"] * (1 - r["j_within_1_10_fraction_of_identified"])))
    json.loads(json.dumps(r))  # JSON-able as is
    assert all(not isinstance(v, float) or math.isfinite(v) for v in r.values())


def test_report_formats(small):
    text = format_report(small)
    assert "J <= 1.10" in text and "cycles to steady" in text and "FOIPTD" in text


def test_cli_wiring():
    args = build_parser().parse_args(["bench", "identification", "--n", "7", "--seed", "3",
                                      "--noise", "0.01", "--json"])
    assert (args.n, args.seed, args.noise, args.json, args.workers) == (7, 3, 0.01, True, 1)
    assert args.func.__name__ == "_cmd_bench_identification"


def test_bad_arguments_are_refused():
    with pytest.raises(InputError, match="n >= 1"):
        bench_identification(n=0, progress=False)


def test_cli_prints_one_object_with_the_lateral_box(cli_out):
    out = cli_out
    assert out["classes_foiptd"] == out["lateral"]["classes_foiptd"] == 9
    assert out["lateral"]["n"] == 1 and out["n"] == 3
    assert "vehicles" not in out
    for key in ("j_within_1_10_fraction", "cycles_to_steady_median", "inference_ms"):
        assert key in out["lateral"]
