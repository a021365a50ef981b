"""Tests of the strict parameter files: flightctl.core.paramfile, flightctl.core.airframe, flightctl.params.

Every bad file is a mutated copy of a shipped file (loaded with ``yaml.safe_load``, changed,
dumped into ``tmp_path``), so each case breaks exactly one rule. A failure must be a
:class:`ParamError` whose message names the file path, the dotted key and the rule.
"""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path

import pytest
import yaml

from flightctl.params import load_setup
from flightctl.params import DEFAULT_GAINS_PATH, SEED001_GAINS_PATH, load_flight_params
from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH, airframe_from_mapping, load_airframe
from flightctl.core.paramfile import ParamError, Section, apply_overrides, load_yaml_mapping

AIRFRAME = yaml.safe_load(Path(DEFAULT_AIRFRAME_PATH).read_text(encoding="utf-8"))
GAINS = yaml.safe_load(Path(DEFAULT_GAINS_PATH).read_text(encoding="utf-8"))


# --------------------------------------------------------------------------- helpers


def _walk(data: dict, dotted: str):
    parts = dotted.split(".")
    node = data
    for part in parts[:-1]:
        node = node[part]
    return node, parts[-1]


def set_(dotted, value):
    def mutate(data):
        node, last = _walk(data, dotted)
        node[last] = value
    return mutate


def set_item(dotted, index, value):
    def mutate(data):
        node, last = _walk(data, dotted)
        node[last][index] = value
    return mutate


def delete(dotted):
    def mutate(data):
        node, last = _walk(data, dotted)
        del node[last]
    return mutate


def scale(dotted, factor, from_key):
    """Set ``dotted`` to ``factor`` times the value at ``from_key``."""
    def mutate(data):
        src_node, src_last = _walk(data, from_key)
        node, last = _walk(data, dotted)
        node[last] = factor * src_node[src_last]
    return mutate


def write_mutated(tmp_path: Path, base: dict, mutate, name: str) -> Path:
    data = copy.deepcopy(base)
    mutate(data)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def assert_param_error(exc: ParamError, path: Path | str, key: str, *rule_fragments: str) -> str:
    msg = str(exc)
    assert isinstance(exc, ValueError)  # the CLI catches ValueError too
    assert exc.source == str(path)
    assert str(path) in msg, msg
    assert exc.key == key, msg
    assert f": {key}: " in msg, msg
    for fragment in rule_fragments:
        assert fragment in exc.rule, msg
        assert fragment in msg, msg
    return msg


# --------------------------------------------------------------------------- shipped files


def test_shipped_airframe_loads():
    frame = load_airframe(DEFAULT_AIRFRAME_PATH)
    assert frame.mass_kg == pytest.approx(0.030)
    assert frame.inertia_kg_m2 == pytest.approx((1.43e-5, 1.43e-5, 2.89e-5))
    assert frame.layout == "x"
    assert frame.source == str(DEFAULT_AIRFRAME_PATH)
    # The published values violate the triangle inequality by 1 % (2.89 > 1.43 + 1.43):
    # within the 5 % tolerance, so they load.
    ixx, iyy, izz = frame.inertia_kg_m2
    assert izz > ixx + iyy
    assert 4 * frame.max_rotor_thrust_n > frame.weight_n


@pytest.mark.parametrize("path", [DEFAULT_GAINS_PATH, SEED001_GAINS_PATH], ids=["gains", "gains_seed001"])
def test_shipped_gains_load(path):
    params = load_flight_params(path)
    assert params.source == str(path)
    assert params.rates.physics_hz == 1000.0
    assert params.rates.attitude_hz == 500.0
    assert params.rates.position_hz == 100.0
    assert params.rates.physics_per_attitude == 2
    assert params.tilt_max_rad == pytest.approx(math.radians(35.0))
    assert len(params.lqr.q_diag) == 12 and len(params.lqr.r_diag) == 4
    assert params.lqr.discrete is False


def test_shipped_gain_values_differ_where_documented():
    tuned = load_flight_params(DEFAULT_GAINS_PATH)
    seed = load_flight_params(SEED001_GAINS_PATH)
    assert tuned.pd_attitude.kp == (484.0, 484.0, 100.0)
    assert seed.pd_attitude.kp == (30.0, 30.0, 20.0)
    assert seed.pd_attitude.kd == (15.0, 15.0, 18.0)
    assert tuned.pd_position == seed.pd_position


def test_default_setup_loads():
    setup = load_setup()
    assert setup.airframe.mass_kg == pytest.approx(0.030)
    assert setup.params.pd_attitude.kp == (484.0, 484.0, 100.0)


# --------------------------------------------------------------------------- airframe: one broken rule each

AIRFRAME_CASES = [
    # id, mutation, dotted key, rule fragments
    ("missing-mass", delete("mass_kg"), "mass_kg", ["missing (required)"]),
    ("missing-inertia-zz", delete("inertia_kg_m2.zz"), "inertia_kg_m2.zz", ["missing (required)"]),
    ("missing-inertia-section", delete("inertia_kg_m2"), "inertia_kg_m2", ["missing (required)"]),
    ("unknown-top", set_("mass_kgs", 0.03), "mass_kgs", ["unknown key"]),
    ("unknown-nested", set_("inertia_kg_m2.xy", 1e-6), "inertia_kg_m2.xy", ["unknown key"]),
    ("string-mass", set_("mass_kg", "heavy"), "mass_kg", ["must be a number", "str", "heavy"]),
    ("string-mass-with-unit", set_("mass_kg", "0.03 kg"), "mass_kg", ["must be a number"]),
    ("bool-gravity", set_("gravity_m_s2", True), "gravity_m_s2", ["must be a number", "bool"]),
    ("bool-mass", set_("mass_kg", False), "mass_kg", ["must be a number", "bool"]),
    ("mapping-for-mass", set_("mass_kg", {"value": 0.03}), "mass_kg", ["must be a number", "dict"]),
    ("list-for-mass", set_("mass_kg", [0.03]), "mass_kg", ["must be a number", "list"]),
    ("null-mass", set_("mass_kg", None), "mass_kg", ["must be a number"]),
    ("number-for-section", set_("inertia_kg_m2", 1.43e-5), "inertia_kg_m2", ["must be a mapping"]),
    ("nan-mass", set_("mass_kg", math.nan), "mass_kg", ["must be finite"]),
    ("inf-arm", set_("arm_length_m", math.inf), "arm_length_m", ["must be finite"]),
    ("minus-inf-drag", set_("drag_coefficient_n_s_m", -math.inf), "drag_coefficient_n_s_m", ["must be finite"]),
    ("nan-inertia", set_("inertia_kg_m2.yy", math.nan), "inertia_kg_m2.yy", ["must be finite"]),
    ("zero-mass", set_("mass_kg", 0.0), "mass_kg", ["must be > 0", "got 0"]),
    ("negative-mass", set_("mass_kg", -0.03), "mass_kg", ["must be > 0", "got -0.03"]),
    ("zero-inertia", set_("inertia_kg_m2.xx", 0), "inertia_kg_m2.xx", ["must be > 0"]),
    ("negative-inertia", set_("inertia_kg_m2.xx", -1.43e-5), "inertia_kg_m2.xx", ["must be > 0", "-1.43e-05"]),
    ("triangle-zz", scale("inertia_kg_m2.zz", 10.0, "inertia_kg_m2.xx"), "inertia_kg_m2.zz",
     ["triangle inequality"]),
    ("triangle-xx", scale("inertia_kg_m2.xx", 10.0, "inertia_kg_m2.zz"), "inertia_kg_m2.xx",
     ["triangle inequality"]),
    ("cannot-lift", set_("max_rotor_speed_rad_s", 10.0), "max_rotor_speed_rad_s",
     ["cannot lift", "weight"]),
    ("unknown-layout", set_("layout", "hexa"), "layout", ["must be one of", "x", "plus", "hexa"]),
    ("slow-motor", set_("motor_time_constant_s", 2.0), "motor_time_constant_s", ["must be <= 1"]),
    ("zero-motor", set_("motor_time_constant_s", 0.0), "motor_time_constant_s", ["must be > 0"]),
    ("negative-drag", set_("drag_coefficient_n_s_m", -0.1), "drag_coefficient_n_s_m", ["must be >= 0"]),
    ("zero-thrust-coefficient", set_("thrust_coefficient_n_s2", 0.0), "thrust_coefficient_n_s2", ["must be > 0"]),
]


@pytest.mark.parametrize("mutate,key,rules", [c[1:] for c in AIRFRAME_CASES], ids=[c[0] for c in AIRFRAME_CASES])
def test_bad_airframe_is_rejected(tmp_path, mutate, key, rules):
    path = write_mutated(tmp_path, AIRFRAME, mutate, "crazyflie_bad.yaml")
    with pytest.raises(ParamError) as info:
        load_airframe(path)
    assert_param_error(info.value, path, key, *rules)


def test_airframe_triangle_message_shows_the_values(tmp_path):
    path = write_mutated(tmp_path, AIRFRAME, set_("inertia_kg_m2.zz", 1.43e-4), "tri.yaml")
    with pytest.raises(ParamError) as info:
        load_airframe(path)
    msg = assert_param_error(info.value, path, "inertia_kg_m2.zz", "triangle inequality")
    assert "0.000143" in msg and "1.43e-05" in msg


def test_airframe_triangle_within_tolerance_loads(tmp_path):
    # 4 % over I_xx + I_yy: inside the documented 5 % measurement tolerance.
    path = write_mutated(tmp_path, AIRFRAME, set_("inertia_kg_m2.zz", 1.04 * 2 * 1.43e-5), "tri_ok.yaml")
    assert load_airframe(path).inertia_kg_m2[2] == pytest.approx(2.9744e-5)


def test_airframe_from_mapping_names_the_given_source():
    data = copy.deepcopy(AIRFRAME)
    data["mass_kg"] = -1
    with pytest.raises(ParamError) as info:
        airframe_from_mapping(data, "somewhere.yaml")
    assert_param_error(info.value, "somewhere.yaml", "mass_kg", "must be > 0")


def test_plus_layout_is_accepted(tmp_path):
    path = write_mutated(tmp_path, AIRFRAME, set_("layout", "plus"), "plus.yaml")
    frame = load_airframe(path)
    assert frame.layout == "plus"
    assert [r.name for r in frame.rotors] == ["1", "2", "3", "4"]


# --------------------------------------------------------------------------- gains: one broken rule each

GAINS_CASES = [
    ("missing-attitude-kp", delete("pd.attitude_kp"), "pd.attitude_kp", ["missing (required)"]),
    ("missing-rates", delete("rates_hz"), "rates_hz", ["missing (required)"]),
    ("missing-discrete", delete("lqr.discrete"), "lqr.discrete", ["missing (required)"]),
    ("unknown-nested", set_("pd.attitude_kpp", [1.0, 2.0, 3.0]), "pd.attitude_kpp", ["unknown key"]),
    ("unknown-top", set_("tilt_max_degs", 35.0), "tilt_max_degs", ["unknown key"]),
    ("unknown-rate", set_("rates_hz.mixer", 500), "rates_hz.mixer", ["unknown key"]),
    ("kp-too-short", set_("pd.position_kp", [17.0, 17.0]), "pd.position_kp", ["must be a list of 3 numbers"]),
    ("kp-too-long", set_("pd.position_kp", [17.0, 17.0, 12.0, 1.0]), "pd.position_kp",
     ["must be a list of 3 numbers"]),
    ("kp-scalar", set_("pd.position_kp", 17.0), "pd.position_kp", ["must be a list of 3 numbers"]),
    ("kp-mapping", set_("pd.position_kp", {"x": 17.0}), "pd.position_kp", ["must be a list of 3 numbers"]),
    ("kp-string-entry", set_item("pd.position_kp", 1, "stiff"), "pd.position_kp[1]", ["must be a finite number"]),
    ("kp-bool-entry", set_item("pd.position_kp", 0, True), "pd.position_kp[0]", ["must be a finite number"]),
    ("kp-nan-entry", set_item("pd.position_kp", 2, math.nan), "pd.position_kp[2]", ["must be a finite number"]),
    ("kp-inf-entry", set_item("pd.attitude_kp", 0, math.inf), "pd.attitude_kp[0]", ["must be a finite number"]),
    ("kd-negative-entry", set_item("pd.position_kd", 0, -1.0), "pd.position_kd[0]", ["must be >= 0"]),
    ("mapping-for-tilt", set_("tilt_max_deg", {"deg": 35}), "tilt_max_deg", ["must be a number", "dict"]),
    ("bool-for-tilt", set_("tilt_max_deg", True), "tilt_max_deg", ["must be a number", "bool"]),
    ("string-for-tilt", set_("tilt_max_deg", "steep"), "tilt_max_deg", ["must be a number"]),
    ("nan-tilt", set_("tilt_max_deg", math.nan), "tilt_max_deg", ["must be finite"]),
    ("inf-integral-limit", set_("integral.limit_m_s2", math.inf), "integral.limit_m_s2", ["must be finite"]),
    # one range for the file and TILT_MAX_DEG: [5, 80] deg (flightctl.params.TILT_MAX_RANGE_DEG)
    ("tilt-90", set_("tilt_max_deg", 90.0), "tilt_max_deg", ["must be <= 80 (got 90)"]),
    ("tilt-80.5", set_("tilt_max_deg", 80.5), "tilt_max_deg", ["must be <= 80"]),
    ("tilt-4", set_("tilt_max_deg", 4.0), "tilt_max_deg", ["must be >= 5 (got 4)"]),
    ("number-for-section", set_("pd", 1.0), "pd", ["must be a mapping"]),
    ("string-for-bool", set_("lqr.discrete", "maybe"), "lqr.discrete", ["must be true or false"]),
    ("q-negative", set_item("lqr.q_diag", 3, -1.0), "lqr.q_diag", ["Q must be positive semi-definite"]),
    ("r-zero", set_item("lqr.r_diag", 2, 0.0), "lqr.r_diag", ["R must be positive definite"]),
    ("r-negative", set_item("lqr.r_diag", 1, -1.0), "lqr.r_diag", ["R must be positive definite"]),
    ("q-wrong-length", set_("lqr.q_diag", [1.0] * 11), "lqr.q_diag", ["must be a list of 12 numbers"]),
    ("r-wrong-length", set_("lqr.r_diag", [1.0] * 3), "lqr.r_diag", ["must be a list of 4 numbers"]),
    ("r-nan-entry", set_item("lqr.r_diag", 0, math.nan), "lqr.r_diag[0]", ["must be a finite number"]),
    ("clamp-zero", set_("lqr.max_position_error_m", 0.0), "lqr.max_position_error_m", ["must be > 0"]),
    ("lag-negative", set_("motor_lag_compensation.effective_time_constant_s", -0.01),
     "motor_lag_compensation.effective_time_constant_s", ["must be >= 0"]),
    ("attitude-300-of-1000", set_("rates_hz.attitude", 300), "rates_hz.attitude",
     ["must divide rates_hz.physics", "not whole"]),
    ("position-70-of-500", set_("rates_hz.position", 70), "rates_hz.position",
     ["must divide rates_hz.attitude", "not whole"]),
    ("attitude-faster-than-physics", set_("rates_hz.attitude", 2000), "rates_hz.attitude",
     ["must divide rates_hz.physics"]),
    ("physics-zero", set_("rates_hz.physics", 0), "rates_hz.physics", ["must be > 0"]),
    ("physics-too-fast", set_("rates_hz.physics", 1e6), "rates_hz.physics", ["must be <= 100000"]),
]


@pytest.mark.parametrize("mutate,key,rules", [c[1:] for c in GAINS_CASES], ids=[c[0] for c in GAINS_CASES])
def test_bad_gains_are_rejected(tmp_path, mutate, key, rules):
    path = write_mutated(tmp_path, GAINS, mutate, "gains_bad.yaml")
    with pytest.raises(ParamError) as info:
        load_flight_params(path)
    assert_param_error(info.value, path, key, *rules)


def test_rate_message_shows_the_ratio(tmp_path):
    path = write_mutated(tmp_path, GAINS, set_("rates_hz.attitude", 300), "rates.yaml")
    with pytest.raises(ParamError) as info:
        load_flight_params(path)
    assert "1000 Hz / 300 Hz = 3.333" in str(info.value)


def test_dividing_rates_load(tmp_path):
    def mutate(data):
        data["rates_hz"].update(physics=1000, attitude=250, position=50)
    params = load_flight_params(write_mutated(tmp_path, GAINS, mutate, "rates_ok.yaml"))
    assert params.rates.physics_per_attitude == 4


def test_q_semidefinite_with_zero_entry_loads(tmp_path):
    # Q only needs to be positive SEMI-definite: a zero weight is allowed.
    path = write_mutated(tmp_path, GAINS, set_item("lqr.q_diag", 5, 0.0), "q_zero.yaml")
    assert load_flight_params(path).lqr.q_diag[5] == 0.0


@pytest.mark.parametrize(
    "key,index,value,expected",
    [("q_diag", 3, -1.0, "entry 3 is -1"), ("r_diag", 2, 0.0, "entry 2 is 0")],
    ids=["q-negative-entry-3", "r-zero-entry-2"],
)
def test_definiteness_message_names_the_offending_entry(tmp_path, key, index, value, expected):
    path = write_mutated(tmp_path, GAINS, set_item(f"lqr.{key}", index, value), "lqr_bad.yaml")
    with pytest.raises(ParamError) as info:
        load_flight_params(path)
    assert expected in str(info.value)


# --------------------------------------------------------------------------- files that are not parameter files


def test_syntax_error_names_file_and_line(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("mass_kg: 0.03\n  bad: : indent\n", encoding="utf-8")
    with pytest.raises(ParamError) as info:
        load_airframe(path)
    exc = info.value
    assert exc.key == ""
    assert str(exc) == f"{path}: not valid YAML at line 2, column 6"


def test_unbalanced_bracket_names_file_and_line(tmp_path):
    path = tmp_path / "unbalanced.yaml"
    path.write_text("mass_kg: 0.03\narm_length_m: 0.046\nlayout: [x, plus\ngravity_m_s2: 9.81\n", encoding="utf-8")
    with pytest.raises(ParamError) as info:
        load_airframe(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ")
    assert "not valid YAML" in msg
    match = re.search(r"at line (\d+), column \d+", msg)
    assert match, msg
    assert int(match.group(1)) in (3, 4)  # opened on line 3, detected on line 4


def test_unbalanced_brace_in_gains_file(tmp_path):
    path = tmp_path / "gains_unbalanced.yaml"
    text = Path(DEFAULT_GAINS_PATH).read_text(encoding="utf-8") + "extra: {a: 1\n"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ParamError) as info:
        load_flight_params(path)
    assert str(path) in str(info.value)
    assert re.search(r"not valid YAML at line \d+", str(info.value))


def test_control_characters_are_not_valid_yaml(tmp_path):
    path = tmp_path / "control.yaml"
    path.write_bytes(b"mass_kg: \x00\x01\x02\x03\n")
    with pytest.raises(ParamError) as info:
        load_airframe(path)
    assert str(path) in str(info.value)
    assert "not valid YAML" in str(info.value)


def test_control_characters_message_gives_a_position(tmp_path):
    path = tmp_path / "control.yaml"
    path.write_bytes(b"mass_kg: 0.03\nlayout: \x00\x01\n")
    with pytest.raises(ParamError) as info:
        load_airframe(path)
    assert re.search(r"line \d+|position \d+", str(info.value))


def test_binary_garbage_is_a_param_error(tmp_path):
    path = tmp_path / "garbage.yaml"
    path.write_bytes(b"\xff\xfe\x00\x80garbage\x81\xc3(\n")
    with pytest.raises(ParamError) as info:
        load_airframe(path)
    assert str(path) in str(info.value)
    assert "not valid YAML" in str(info.value)


def test_binary_garbage_is_rejected_somehow(tmp_path):
    # Whatever the message, a non-UTF-8 file never loads (and is a ValueError, which the CLI reports).
    path = tmp_path / "garbage.yaml"
    path.write_bytes(b"\xff\xfe\x00\x80garbage\x81\xc3(\n")
    with pytest.raises(ValueError):
        load_airframe(path)


@pytest.mark.parametrize("content", ["- 1\n- 2\n", "just a string\n", "42\n", ""], ids=["list", "str", "int", "empty"])
def test_top_level_must_be_a_mapping(tmp_path, content):
    path = tmp_path / "not_mapping.yaml"
    path.write_text(content, encoding="utf-8")
    with pytest.raises(ParamError) as info:
        load_flight_params(path)
    assert str(info.value) == f"{path}: top level must be a mapping of keys to values"
    assert info.value.key == ""


def test_top_level_list_of_the_real_file(tmp_path):
    path = tmp_path / "listed.yaml"
    path.write_text(yaml.safe_dump([AIRFRAME]), encoding="utf-8")
    with pytest.raises(ParamError, match="top level must be a mapping"):
        load_airframe(path)


@pytest.mark.parametrize("loader", [load_airframe, load_flight_params, load_yaml_mapping],
                         ids=["airframe", "gains", "mapping"])
def test_missing_file_names_the_file(tmp_path, loader):
    path = tmp_path / "does_not_exist.yaml"
    with pytest.raises(ParamError) as info:
        loader(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ")
    assert "cannot read file" in msg
    assert info.value.source == str(path)


def test_directory_instead_of_file(tmp_path):
    with pytest.raises(ParamError, match="cannot read file"):
        load_flight_params(tmp_path)


def test_unknown_non_string_keys_are_a_param_error(tmp_path):
    data = copy.deepcopy(AIRFRAME)
    data[1] = "one"
    data["bogus"] = 2
    path = tmp_path / "mixed_keys.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    with pytest.raises(ParamError, match="unknown key"):
        load_airframe(path)


# --------------------------------------------------------------------------- numbers PyYAML reads as strings


def test_exponent_without_dot_is_a_number(tmp_path):
    text = Path(DEFAULT_AIRFRAME_PATH).read_text(encoding="utf-8")
    text = re.sub(r"^mass_kg: .*$", "mass_kg: 3e-2", text, flags=re.M)
    text = re.sub(r"^  xx: .*$", "  xx: 143e-7", text, flags=re.M)
    path = tmp_path / "exp.yaml"
    path.write_text(text, encoding="utf-8")
    raw = yaml.safe_load(text)
    assert raw["mass_kg"] == "3e-2"  # precondition: YAML 1.1 reads it as a string
    assert raw["inertia_kg_m2"]["xx"] == "143e-7"
    frame = load_airframe(path)
    assert frame.mass_kg == pytest.approx(0.03)
    assert frame.inertia_kg_m2[0] == pytest.approx(1.43e-5)


def test_exponent_without_dot_in_a_vector(tmp_path):
    text = Path(DEFAULT_GAINS_PATH).read_text(encoding="utf-8")
    text, count = re.subn(r"q_diag: \[[^,]+, [^,]+,", "q_diag: [5e-5, 5E-5,", text)
    assert count == 1
    path = tmp_path / "exp_gains.yaml"
    path.write_text(text, encoding="utf-8")
    assert yaml.safe_load(text)["lqr"]["q_diag"][:2] == ["5e-5", "5E-5"]
    assert load_flight_params(path).lqr.q_diag[:2] == pytest.approx((5e-5, 5e-5))


def test_non_numeric_string_still_rejected():
    s = Section("f.yaml", {"a": "1e", "b": "e5", "c": "nan"})
    for key in ("a", "b", "c"):
        with pytest.raises(ParamError, match="must be a number"):
            s.number(key)


# --------------------------------------------------------------------------- ParamError and Section


def test_param_error_format():
    exc = ParamError("params/x.yaml", "inertia_kg_m2.xx", "must be > 0 (got -1.43e-05)")
    assert str(exc) == "params/x.yaml: inertia_kg_m2.xx: must be > 0 (got -1.43e-05)"
    assert (exc.source, exc.key, exc.rule) == ("params/x.yaml", "inertia_kg_m2.xx", "must be > 0 (got -1.43e-05)")
    assert str(ParamError("f.yaml", "", "not valid YAML")) == "f.yaml: not valid YAML"


def test_section_prefix_and_finish():
    s = Section("f.yaml", {"outer": {"a": 1, "b": 2}})
    inner = s.section("outer")
    assert inner.number("a") == 1.0
    with pytest.raises(ParamError) as info:
        inner.finish()
    assert info.value.key == "outer.b"
    s.finish()  # 'outer' was consumed


# --------------------------------------------------------------------------- overrides


def test_apply_overrides_nested_and_top_level():
    result = apply_overrides(GAINS, ["pd.attitude_kp=[1,2,3]", "tilt_max_deg=20"], "gains.yaml")
    assert result["pd"]["attitude_kp"] == [1, 2, 3]
    assert result["tilt_max_deg"] == 20
    # The input is not modified (a deep copy is returned).
    assert GAINS["pd"]["attitude_kp"] == [484.0, 484.0, 100.0]
    assert GAINS["tilt_max_deg"] == 35.0
    frame_data = apply_overrides(AIRFRAME, ["motor_time_constant_s=0.005"], "crazyflie.yaml")
    assert frame_data["motor_time_constant_s"] == 0.005
    assert AIRFRAME["motor_time_constant_s"] == 0.072


def test_apply_overrides_does_not_alias_nested_input():
    data = {"a": {"b": [1, 2]}}
    result = apply_overrides(data, [], "x")
    result["a"]["b"].append(3)
    assert data == {"a": {"b": [1, 2]}}


def test_load_setup_overrides_go_to_the_right_file():
    setup = load_setup(overrides=["pd.attitude_kp=[1,2,3]", "motor_time_constant_s=0.072"])
    assert setup.params.pd_attitude.kp == (1.0, 2.0, 3.0)
    assert setup.airframe.motor_time_constant_s == 0.072
    # The rest is untouched.
    default = load_setup()
    assert setup.params.pd_attitude.kd == default.params.pd_attitude.kd
    assert setup.airframe.mass_kg == default.airframe.mass_kg


def test_load_flight_params_and_airframe_accept_overrides():
    params = load_flight_params(DEFAULT_GAINS_PATH, ["rates_hz.attitude=200", "lqr.discrete=true"])
    assert params.rates.attitude_hz == 200.0 and params.lqr.discrete is True
    frame = load_airframe(DEFAULT_AIRFRAME_PATH, ["mass_kg=3.5e-2", "layout=plus"])
    assert frame.mass_kg == pytest.approx(0.035) and frame.layout == "plus"


def test_override_exponent_without_dot():
    assert load_airframe(DEFAULT_AIRFRAME_PATH, ["mass_kg=35e-3"]).mass_kg == pytest.approx(0.035)


def test_override_unknown_top_level_key_lists_known_keys():
    with pytest.raises(ParamError) as info:
        apply_overrides(AIRFRAME, ["mass_kgs=0.03"], "crazyflie.yaml")
    msg = assert_param_error(info.value, "crazyflie.yaml", "mass_kgs", "no such parameter to override")
    assert "known here:" in msg
    for key in ("mass_kg", "arm_length_m", "inertia_kg_m2", "layout"):
        assert key in info.value.rule


def test_override_unknown_nested_key_lists_known_keys():
    with pytest.raises(ParamError) as info:
        apply_overrides(GAINS, ["pd.attitude_kpp=[1,2,3]"], "gains.yaml")
    assert_param_error(info.value, "gains.yaml", "pd.attitude_kpp", "no such parameter to override")
    assert "attitude_kp, attitude_kd" not in info.value.rule  # sorted, not file order
    for key in ("attitude_kd", "attitude_kp", "position_kp", "position_kd"):
        assert key in info.value.rule


def test_override_into_a_non_mapping():
    with pytest.raises(ParamError) as info:
        apply_overrides(AIRFRAME, ["mass_kg.value=0.03"], "crazyflie.yaml")
    assert info.value.key == "mass_kg.value"
    assert "(not a mapping)" in str(info.value)


def test_load_setup_unknown_nested_key_lists_known_keys():
    with pytest.raises(ParamError) as info:
        load_setup(overrides=["pd.attitude_kpp=[1,2,3]"])
    assert_param_error(info.value, DEFAULT_GAINS_PATH, "pd.attitude_kpp", "no such parameter", "attitude_kp")


def test_load_setup_unknown_top_level_key_is_rejected():
    with pytest.raises(ParamError) as info:
        load_setup(overrides=["nonsense_key=1"])
    exc = info.value
    assert exc.key == "nonsense_key"
    assert "nonsense_key" in str(exc)
    assert str(DEFAULT_AIRFRAME_PATH) in str(exc) and str(DEFAULT_GAINS_PATH) in str(exc)


def test_load_setup_unknown_top_level_key_lists_known_keys():
    with pytest.raises(ParamError) as info:
        load_setup(overrides=["mass_kgs=0.03"])
    msg = str(info.value)
    assert "mass_kg," in msg or "mass_kg)" in msg
    assert "tilt_max_deg" in msg


@pytest.mark.parametrize("item", ["mass_kg", "pd.attitude_kp", "mass_kg 0.03"])
def test_override_without_equals_is_rejected(item):
    with pytest.raises(ParamError) as info:
        apply_overrides({**AIRFRAME, **GAINS}, [item], "both.yaml")
    assert "override must look like key=value" in str(info.value)
    assert info.value.key == item


@pytest.mark.parametrize("item", ["mass_kg", "pd.attitude_kp"])
def test_load_setup_override_without_equals_is_rejected(item):
    with pytest.raises(ParamError, match="override must look like key=value"):
        load_setup(overrides=[item])


def test_override_unparseable_value():
    with pytest.raises(ParamError) as info:
        apply_overrides(GAINS, ["pd.attitude_kp=[1,2"], "gains.yaml")
    assert info.value.key == "pd.attitude_kp"
    assert "cannot parse override value" in str(info.value)


@pytest.mark.parametrize(
    "item,path,key,rule",
    [
        ("mass_kg=-1", DEFAULT_AIRFRAME_PATH, "mass_kg", "must be > 0"),
        ("inertia_kg_m2.xx=0", DEFAULT_AIRFRAME_PATH, "inertia_kg_m2.xx", "must be > 0"),
        ("max_rotor_speed_rad_s=10", DEFAULT_AIRFRAME_PATH, "max_rotor_speed_rad_s", "cannot lift"),
        ("pd.attitude_kp=[1,2]", DEFAULT_GAINS_PATH, "pd.attitude_kp", "must be a list of 3 numbers"),
        ("rates_hz.attitude=300", DEFAULT_GAINS_PATH, "rates_hz.attitude", "must divide"),
        ("lqr.r_diag=[0.1,0,1,1]", DEFAULT_GAINS_PATH, "lqr.r_diag", "R must be positive definite"),
        ("tilt_max_deg=.nan", DEFAULT_GAINS_PATH, "tilt_max_deg", "must be finite"),
        ("tilt_max_deg=", DEFAULT_GAINS_PATH, "tilt_max_deg", "must be a number"),
    ],
)
def test_override_breaking_a_rule_names_file_and_key(item, path, key, rule):
    with pytest.raises(ParamError) as info:
        load_setup(overrides=[item])
    assert_param_error(info.value, path, key, rule)


def test_override_breaking_a_rule_via_load_airframe():
    with pytest.raises(ParamError) as info:
        load_airframe(DEFAULT_AIRFRAME_PATH, ["mass_kg=-1"])
    assert_param_error(info.value, DEFAULT_AIRFRAME_PATH, "mass_kg", "must be > 0 (got -1)")


# --------------------------------------------------------------------------- all or nothing


def test_setup_is_all_or_nothing_bad_gains(tmp_path):
    # A good airframe and a gains file whose very last key is bad: no Setup at all.
    path = write_mutated(tmp_path, GAINS, set_("lqr.max_position_error_m", 0.0), "gains_last_bad.yaml")
    with pytest.raises(ParamError):
        load_setup(DEFAULT_AIRFRAME_PATH, path)


def test_setup_is_all_or_nothing_bad_airframe(tmp_path):
    path = write_mutated(tmp_path, AIRFRAME, set_("drag_coefficient_n_s_m", -1.0), "air_last_bad.yaml")
    with pytest.raises(ParamError):
        load_setup(path, DEFAULT_GAINS_PATH)


def test_setup_one_bad_override_among_good_ones():
    with pytest.raises(ParamError):
        load_setup(overrides=["motor_time_constant_s=0.072", "pd.attitude_kp=[1,2,3]", "mass_kg=-1"])
