"""The generic validated loader: frozen dataclasses from YAML, errors that name the key."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import pytest

from dynest.companion.config import (
    TOP_LEVEL_SECTIONS,
    ConfigError,
    check_sections,
    from_mapping,
    load_sections,
    load_yaml,
    to_mapping,
)


@dataclass(frozen=True)
class Inner:
    rate_hz: float = 100.0
    enabled: bool = True
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    count: int = 3
    mode: Literal["a", "b"] = "a"
    limit: float | None = None
    inner: Inner = field(default_factory=Inner)


def test_defaults_and_coercion():
    cfg = from_mapping(Outer, {"count": 5, "inner": {"rate_hz": 10, "offset_m": [1, 2, 3]}})
    assert cfg.count == 5
    assert cfg.inner.rate_hz == 10.0 and isinstance(cfg.inner.rate_hz, float)
    assert cfg.inner.offset_m == (1.0, 2.0, 3.0)
    assert cfg.limit is None
    assert from_mapping(Outer, None) == Outer()


def test_round_trip():
    cfg = from_mapping(Outer, {"mode": "b", "limit": 2.5})
    assert from_mapping(Outer, to_mapping(cfg)) == cfg


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        ({"cuont": 1}, "unknown key(s) ['cuont']"),
        ({"inner": {"rate": 1}}, "inner: unknown key(s) ['rate']"),
        ({"count": 1.5}, "count: expected an integer"),
        ({"count": True}, "count: expected an integer"),
        ({"inner": {"enabled": "yes"}}, "inner.enabled: expected true or false"),
        ({"inner": {"rate_hz": "fast"}}, "inner.rate_hz: expected a number"),
        ({"inner": {"rate_hz": float("nan")}}, "inner.rate_hz: expected a finite number"),
        ({"inner": {"rate_hz": -1}}, "inner: rate_hz must be > 0"),
        ({"inner": {"offset_m": [1, 2]}}, "inner.offset_m: expected 3 items"),
        ({"mode": "c"}, "mode: 'c' is not one of ['a', 'b']"),
        ({"inner": [1, 2]}, "inner: expected a mapping"),
    ],
)
def test_errors_name_the_key(data, fragment):
    with pytest.raises(ConfigError) as err:
        from_mapping(Outer, data)
    assert fragment in str(err.value)


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


def test_load_yaml_errors(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("sim: [unclosed\n")
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_yaml(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_yaml(tmp_path / "missing.yaml")
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("42\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_yaml(scalar)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert load_yaml(empty) == {}


def test_sections():
    registry = ("outer", "other", "absent")
    out = load_sections({"outer": {"count": 7}, "other": {"anything": 1}},
                        {"outer": Outer, "other": None, "absent": Inner}, registry=registry)
    assert out["outer"].count == 7
    assert out["absent"] == Inner()
    assert "other" not in out
    # "other" is registered but not read by this program: skipped, never checked
    assert load_sections({"other": [1]}, {"outer": Outer}, registry=registry) == {
        "outer": Outer()}
    with pytest.raises(ConfigError, match=r"unknown top-level section 'typo'; valid sections"):
        load_sections({"typo": {}}, {"outer": Outer}, registry=registry)
    with pytest.raises(ConfigError, match=r"f.yaml: unknown top-level section 'outr' "
                                          r"\(did you mean 'outer'\?\)"):
        load_sections({"outr": {}}, {"outer": Outer}, source="f.yaml", registry=registry)
    with pytest.raises(ConfigError, match=r"sections \['a', 'b'\]"):
        load_sections({"a": 1, "b": 2}, {"outer": Outer}, registry=registry)
    with pytest.raises(ConfigError, match="outer: expected a mapping, got list"):
        load_sections({"outer": [1]}, {"outer": Outer}, registry=registry)
    with pytest.raises(ValueError, match="not registered"):  # a program's bug
        load_sections({}, {"unregistered": Outer}, registry=registry)


def test_the_registry_names_the_project_sections():
    assert set(TOP_LEVEL_SECTIONS) == {"sim", "service", "filters"}
    with pytest.raises(ConfigError, match=r"unknown top-level section 'simm' "
                                          r"\(did you mean 'sim'\?\)"):
        check_sections({"simm": {}, "service": {}})
    check_sections({"sim": {}, "service": {}, "filters": {}})


def test_unknown_keys_get_a_suggestion():
    with pytest.raises(ConfigError) as err:
        from_mapping(Outer, {"inner": {"rate_hzz": 1}})
    assert "inner: unknown key(s) ['rate_hzz'] (did you mean 'rate_hz'?)" in str(err.value)
    with pytest.raises(ConfigError) as err:
        from_mapping(Outer, {"nmae": 1, "zzzz": 2})
    assert "(did you mean 'name' for 'nmae'?)" in str(err.value)
    with pytest.raises(ConfigError) as err:
        from_mapping(Outer, {"zzzz": 2})
    assert "did you mean" not in str(err.value)


def test_binary_and_non_utf8_files_are_config_errors(tmp_path):
    binary = tmp_path / "model.onnx"
    binary.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(ConfigError) as err:
        load_yaml(binary)
    msg = str(err.value)
    assert msg.startswith(f"{binary}: not a UTF-8 text file (byte 0x80 at offset 128)")
    nul = tmp_path / "nul.yaml"
    nul.write_bytes(b"sim:\x00\x01\n")  # valid UTF-8, not YAML: one line naming the file
    with pytest.raises(ConfigError) as err:
        load_yaml(nul)
    assert str(err.value).startswith(f"{nul}: malformed YAML") and "\n" not in str(err.value)
