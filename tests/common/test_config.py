"""Scenario configuration: TOML loading, dict <-> dataclasses, overrides, TOML writing, key reference."""

import dataclasses
import math
import tomllib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import (apply_overrides, dump_toml, from_dict, key_reference, load_toml, merge,
                           to_dict)
from common.params import ConfigError, Params, param


@dataclasses.dataclass(frozen=True)
class Plant(Params):
    inertia_kgm2: float = param(0.01, unit="kg·m²", min=0, min_exclusive=True, help="rotor inertia")
    mass_kg: float = param(1.0, unit="kg", min=0, min_exclusive=True, help="moving mass")
    damping_Nms: float = param(0.0, unit="N·m·s", min=0, help="viscous friction")


@dataclasses.dataclass(frozen=True)
class Fault(Params):
    kind: str = param("drop", choices=("drop", "delay"), help="fault kind")
    t_s: float = param(1.0, unit="s", min=0, help="onset time")
    extra_s: float = param(0.0, unit="s", min=0, help="extra delay")


@dataclasses.dataclass(frozen=True)
class Side(Params):
    plant: Plant = param(factory=Plant)
    gains: tuple[float, ...] = param((1.0, 2.0), help="controller gains")


@dataclasses.dataclass(frozen=True)
class Scenario(Params):
    name: str = param("base", help="label")
    mode: str = param("position", choices=("position", "force"), help="control mode")
    enabled: bool = param(True, help="switch")
    seed: int = param(0, min=0, help="noise seed")
    x: float = param(0.5, unit="m", help="some length")
    offset_m: float | None = param(None, unit="m", help="optional offset")
    slave: Side = param(factory=Side)
    master: Side = param(factory=lambda: Side(plant=Plant(mass_kg=2.0)))
    faults: tuple[Fault, ...] = param((Fault(),), help="fault schedule")

    def check(self) -> None:
        if self.mode == "force" and not self.enabled:
            raise ConfigError("mode 'force' needs enabled = true")


# --------------------------------------------------------------------------- load_toml


def test_load_toml_reads_file(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('seed = 3\n[slave.plant]\nmass_kg = 2.5\n')
    assert load_toml(p) == {"seed": 3, "slave": {"plant": {"mass_kg": 2.5}}}


def test_load_toml_syntax_error_names_file_and_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('seed = 3\nname = "unterminated\nx = 1\n')
    with pytest.raises(ConfigError) as e:
        load_toml(p)
    msg = str(e.value)
    assert "bad.toml" in msg and "line 2" in msg


def test_load_toml_missing_file_and_directory(tmp_path):
    with pytest.raises(ConfigError, match="nope.toml: no such file"):
        load_toml(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="is a directory"):
        load_toml(tmp_path)


def test_load_toml_not_utf8(tmp_path):
    p = tmp_path / "bin.toml"
    p.write_bytes(b"x = \xff\xfe\n")
    with pytest.raises(ConfigError, match="bin.toml"):
        load_toml(p)


# --------------------------------------------------------------------------- from_dict


def test_from_dict_defaults_and_partial_nested():
    s = from_dict(Scenario, {"seed": 4, "master": {"plant": {"inertia_kgm2": 0.5}}})
    assert s.seed == 4
    assert s.master.plant.inertia_kgm2 == 0.5
    # the parent's customised default for the group is kept for keys not given
    assert s.master.plant.mass_kg == 2.0
    assert s.slave == Side()
    assert from_dict(Scenario, {}) == Scenario()


def test_unknown_key_names_key_and_suggests_close_match():
    with pytest.raises(ConfigError) as e:
        from_dict(Scenario, {"slave": {"plant": {"inertia_kgm": 1.0}}})
    msg = str(e.value)
    assert "unknown key 'slave.plant.inertia_kgm'" in msg
    assert "did you mean 'slave.plant.inertia_kgm2'" in msg
    assert "inertia_kgm2, mass_kg" in msg  # lists the keys valid there


def test_unknown_key_at_wrong_level_suggests_full_path():
    with pytest.raises(ConfigError) as e:
        from_dict(Scenario, {"slave": {"mass_kg": 1.0}})
    assert "slave.plant.mass_kg" in str(e.value)


def test_negative_inertia_names_full_dotted_field():
    with pytest.raises(ConfigError) as e:
        from_dict(Scenario, {"slave": {"plant": {"inertia_kgm2": -1.0}}})
    assert str(e.value) == "slave.plant.inertia_kgm2: must be > 0 kg·m², got -1.0"


def test_zero_mass_rejected_exclusive_minimum():
    with pytest.raises(ConfigError, match=r"^master\.plant\.mass_kg: must be > 0"):
        from_dict(Scenario, {"master": {"plant": {"mass_kg": 0}}})


def test_type_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"^seed: expected an integer"):
        from_dict(Scenario, {"seed": 1.5})
    with pytest.raises(ConfigError, match=r"^enabled: expected true or false"):
        from_dict(Scenario, {"enabled": 1})
    with pytest.raises(ConfigError, match=r"^mode: 'speed' is not one of position, force"):
        from_dict(Scenario, {"mode": "speed"})
    with pytest.raises(ConfigError, match=r"^slave: expected a table"):
        from_dict(Scenario, {"slave": 3})
    with pytest.raises(ConfigError, match=r"^slave\.gains\[1\]: expected a number"):
        from_dict(Scenario, {"slave": {"gains": [1.0, "a"]}})


def test_array_of_tables_read_into_tuple():
    s = from_dict(Scenario, {"faults": [{"kind": "delay", "extra_s": 0.2}, {"t_s": 3.0}]})
    assert s.faults == (Fault(kind="delay", extra_s=0.2), Fault(t_s=3.0))
    with pytest.raises(ConfigError) as e:
        from_dict(Scenario, {"faults": [{}, {"t_ss": 1.0}]})
    assert "unknown key 'faults[1].t_ss'" in str(e.value) and "'faults[1].t_s'" in str(e.value)
    with pytest.raises(ConfigError, match=r"^faults\[0\]\.t_s: must be >= 0"):
        from_dict(Scenario, {"faults": [{"t_s": -1.0}]})
    with pytest.raises(ConfigError, match="array of tables"):
        from_dict(Scenario, {"faults": 3})


@dataclasses.dataclass(frozen=True)
class _ProcessFault(Fault):
    """A subclass element type that widens an inherited field's choices and adds a cross-field check."""

    kind: str = param("drop", choices=("drop", "delay", "kill"), help="fault kind")
    target: str = param("any", choices=("any", "slave"), help="what is killed")

    def check(self) -> None:
        if self.kind != "kill" and self.target != "any":
            raise ConfigError(f"{type(self).__name__}.target: only a kill has a target")


@dataclasses.dataclass(frozen=True)
class _ProcScenario(Params):
    faults: tuple[_ProcessFault, ...] = param((), help="fault schedule")


def test_array_of_subclassed_tables_checks_and_names_the_element(tmp_path):
    path = tmp_path / "f.toml"
    path.write_text('[[faults]]\nkind = "kill"\ntarget = "slave"\n\n[[faults]]\nt_s = 2.5\n')
    s = from_dict(_ProcScenario, load_toml(path))
    assert s.faults == (_ProcessFault(kind="kill", target="slave"), _ProcessFault(t_s=2.5))
    assert from_dict(_ProcScenario, tomllib.loads(dump_toml(to_dict(s)))) == s
    with pytest.raises(ConfigError, match=r"^faults\[1\]\.target: only a kill has a target$"):
        from_dict(_ProcScenario, {"faults": [{"kind": "kill"}, {"kind": "drop", "target": "slave"}]})
    with pytest.raises(ConfigError, match=r"^faults\[0\]\.kind: 'boom' is not one of drop, delay, kill$"):
        from_dict(_ProcScenario, {"faults": [{"kind": "boom"}]})
    with pytest.raises(ConfigError, match=r"faults\[0\]\.target: only a kill"):
        apply_overrides(_ProcScenario(faults=(_ProcessFault(),)), ['faults[0].target="slave"'])


def test_cross_field_check_error_passes_through():
    with pytest.raises(ConfigError, match="needs enabled = true"):
        from_dict(Scenario, {"mode": "force", "enabled": False})


def test_optional_field_none_string():
    assert from_dict(Scenario, {"offset_m": 0.25}).offset_m == 0.25
    assert from_dict(Scenario, {"offset_m": "none"}).offset_m is None


def test_from_dict_missing_required_key():
    @dataclasses.dataclass(frozen=True)
    class Req(Params):
        a: float = param(unit="m", help="required")

    with pytest.raises(ConfigError, match="a: missing required key"):
        from_dict(Req, {})
    assert from_dict(Req, {"a": 1}).a == 1.0


# --------------------------------------------------------------------------- merge


def test_merge_partial_over_instance():
    base = Scenario(seed=7, slave=Side(gains=(3.0,)))
    s = merge(base, {"slave": {"plant": {"mass_kg": 4.0}}, "name": "x"})
    assert s.seed == 7 and s.name == "x"
    assert s.slave.gains == (3.0,) and s.slave.plant.mass_kg == 4.0
    assert base.slave.plant.mass_kg == 1.0  # original untouched
    # an array replaces the whole tuple
    assert merge(base, {"faults": []}).faults == ()
    with pytest.raises(ConfigError, match="unknown key 'slave.plantt'"):
        merge(base, {"slave": {"plantt": {}}})


# --------------------------------------------------------------------------- overrides


def test_overrides_scalars_strings_bools():
    s = apply_overrides(Scenario(), ["x=1.5", "enabled=true", 'name="hello world"', "mode=force", "seed=3"])
    assert (s.x, s.enabled, s.name, s.mode, s.seed) == (1.5, True, "hello world", "force", 3)
    assert apply_overrides(Scenario(), ["name=v1.0"]).name == "v1.0"  # unparsable -> raw string
    assert apply_overrides(Scenario(), ["name=123"]).name == "123"  # non-string for a str key -> raw
    assert apply_overrides(Scenario(), [" x = 2 "]).x == 2.0


def test_overrides_nested_and_tuple_fields():
    s = apply_overrides(Scenario(), ["slave.plant.inertia_kgm2=0.02", "master.gains=[4, 5, 6]",
                                     "slave.gains[1]=9"])
    assert s.slave.plant.inertia_kgm2 == 0.02
    assert s.master.gains == (4.0, 5.0, 6.0) and all(isinstance(g, float) for g in s.master.gains)
    assert s.slave.gains == (1.0, 9.0)
    s = apply_overrides(Scenario(), ['faults=[{kind = "delay", extra_s = 0.1}, {t_s = 2.0}]'])
    assert s.faults == (Fault(kind="delay", extra_s=0.1), Fault(t_s=2.0))
    s = apply_overrides(s, ["faults[1].kind=delay", "faults[0].t_s=0.5"])
    assert s.faults == (Fault(kind="delay", extra_s=0.1, t_s=0.5), Fault(kind="delay", t_s=2.0))
    assert apply_overrides(Scenario(), ["offset_m=0.1"]).offset_m == 0.1
    assert apply_overrides(Scenario(offset_m=0.1), ["offset_m=none"]).offset_m is None


def test_override_nan_rejected_naming_key():
    with pytest.raises(ConfigError) as e:
        apply_overrides(Scenario(), ["x=nan"])
    msg = str(e.value)
    assert "'x=nan'" in msg and "x: must be finite" in msg
    with pytest.raises(ConfigError, match=r"slave\.plant\.mass_kg: must be finite"):
        apply_overrides(Scenario(), ["slave.plant.mass_kg=inf"])


@pytest.mark.parametrize("item, fragment", [
    ("x", "missing '='"),
    ("=3", "empty key"),
    ("seed=abc", "cannot parse value 'abc' for key 'seed'"),
    ("x=", "empty value for key 'x'"),
    ("slave.plant.inertia_kgm=1", "did you mean 'slave.plant.inertia_kgm2'"),
    ("nosuch=1", "unknown key 'nosuch'"),
    ("x.y=1", "'x' is a value"),
    ("faults[5].t_s=1", "index out of range"),
    ("seed[0]=1", "not a list"),
    ("slave.plant.mass_kg=-2", "slave.plant.mass_kg: must be > 0"),
    ("mode=speed", "mode: 'speed' is not one of"),
])
def test_override_errors_name_key_and_value(item, fragment):
    with pytest.raises(ConfigError) as e:
        apply_overrides(Scenario(), [item])
    msg = str(e.value)
    assert fragment in msg
    assert repr(item) in msg  # the whole KEY=VALUE is named
    assert "\n" not in msg


# --------------------------------------------------------------------------- to_dict / dump_toml


def test_to_dict_plain_types():
    d = to_dict(Scenario())
    assert d["slave"] == {"plant": {"inertia_kgm2": 0.01, "mass_kg": 1.0, "damping_Nms": 0.0},
                          "gains": [1.0, 2.0]}
    assert d["faults"] == [{"kind": "drop", "t_s": 1.0, "extra_s": 0.0}]
    assert d["offset_m"] is None


def _roundtrip(s):
    text = dump_toml(to_dict(s))
    return from_dict(type(s), tomllib.loads(text))


def test_round_trip_through_file(tmp_path):
    s = apply_overrides(Scenario(), ['name="quote \\" and \\\\ back\\nslash"', "x=1e-300", "seed=12345678901",
                                     "slave.plant.inertia_kgm2=0.1", "master.gains=[]", "offset_m=-0.3",
                                     'faults=[{kind="delay", t_s=0.1}, {}, {extra_s=5e-7}]'])
    p = tmp_path / "s.toml"
    p.write_text(dump_toml(to_dict(s), header="written by a test\n\nsecond line"))
    back = from_dict(Scenario, load_toml(p))
    assert back == s
    assert _roundtrip(Scenario()) == Scenario()


def test_dump_toml_layout():
    text = dump_toml({"a": 1, "t": {"b": True, "u": {"c": "x"}}, "arr": [{"k": 1.5}, {"k": 2.0, "s": {"z": 0}}],
                      "empty": [], "nested": [[1, 2], [3]], "mixed": [1, {"q": 2}], "f": float("inf")})
    assert tomllib.loads(text) == {"a": 1, "t": {"b": True, "u": {"c": "x"}},
                                   "arr": [{"k": 1.5}, {"k": 2.0, "s": {"z": 0}}], "empty": [],
                                   "nested": [[1, 2], [3]], "mixed": [1, {"q": 2}], "f": math.inf}
    assert "[[arr]]" in text and "[t.u]" in text
    assert tomllib.loads(dump_toml({"we ird.key": {"ü": 1}})) == {"we ird.key": {"ü": 1}}


def test_dump_toml_numpy_values():
    np = pytest.importorskip("numpy")
    text = dump_toml({"a": np.float64(0.1), "b": np.int64(3), "c": np.array([1.0, 2.5]), "d": np.bool_(True)})
    assert tomllib.loads(text) == {"a": 0.1, "b": 3, "c": [1.0, 2.5], "d": True}


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(
    st.text(min_size=1, max_size=8),
    st.one_of(st.floats(allow_nan=False), st.integers(-2**63, 2**63 - 1), st.booleans(), st.text(max_size=20),
              st.lists(st.floats(allow_nan=False), max_size=4),
              st.dictionaries(st.text(min_size=1, max_size=5), st.floats(allow_nan=False), max_size=3)),
    max_size=6))
def test_dump_toml_round_trips_exactly(d):
    assert tomllib.loads(dump_toml(d)) == d


@settings(max_examples=100, deadline=None)
@given(st.floats(min_value=0, exclude_min=True, allow_infinity=False),
       st.floats(allow_nan=False, allow_infinity=False), st.integers(0, 10**12),
       st.lists(st.floats(min_value=0, allow_infinity=False), max_size=3))
def test_scenario_round_trip_property(inertia, x, seed, onsets):
    s = Scenario(x=x, seed=seed, slave=Side(plant=Plant(inertia_kgm2=inertia)),
                 faults=tuple(Fault(t_s=t) for t in onsets))
    assert _roundtrip(s) == s


# --------------------------------------------------------------------------- key reference


def _key_block(lines: list[str], key: str) -> str:
    """A key's block in :func:`key_reference`: its line and the indented lines under it."""
    i = next(n for n, line in enumerate(lines) if line.startswith(key + " = "))
    block = [lines[i]]
    for line in lines[i + 1:]:
        if not line.startswith("    "):
            break
        block.append(line.strip())
    return " ".join(block)


@pytest.mark.parametrize("width", [60, 100, 200])
def test_key_reference_table(width):
    text = key_reference(Scenario, width=width)
    lines = text.splitlines()
    assert lines[0] == "KEY = DEFAULT  (type, unit, range)"
    assert max(len(line) for line in lines) <= width          # it fits the terminal (it was 423-602 wide)
    row = _key_block(lines, "slave.plant.inertia_kgm2")
    assert "float" in row and "kg·m²" in row and "= 0.01" in row and "> 0" in row and "rotor inertia" in row
    master_mass = _key_block(lines, "master.plant.mass_kg")
    assert "= 2.0 " in master_mass  # the default actually used, not the group class's
    assert "one of drop, delay" in _key_block(lines, "faults[].kind")
    assert "one of position, force" in _key_block(lines, "mode")
