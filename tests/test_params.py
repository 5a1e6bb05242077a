"""Parameter files: defaults load; every kind of mistake is named with the key and the file."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from ecu.params import (
    DEFAULT_PARAMETER_FILE,
    ParameterError,
    load_parameters,
    parse_override,
    read_yaml,
)


def write_variant(tmp_path: Path, edit) -> Path:  # type: ignore[no-untyped-def]
    data = yaml.safe_load(DEFAULT_PARAMETER_FILE.read_text().replace("e6", "e+6").replace(
        "e-4", "e-04"))
    edit(data)
    path = tmp_path / "actuator.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_exponent_notation_is_read_as_a_number() -> None:
    """``5.0e6`` in the file is a float (stock PyYAML 1.1 would read a string), and the
    derived rod area is A_A - A_B."""
    p = load_parameters()
    assert isinstance(p.actuator.presliding_stiffness_n_per_m, float)
    assert p.actuator.area_rod_m2 == pytest.approx(p.actuator.area_a_m2 - p.actuator.area_b_m2)


def test_unknown_key_is_named(tmp_path: Path) -> None:
    path = write_variant(tmp_path, lambda d: d["actuator"].update(mass_kgg=10.0))
    with pytest.raises(ParameterError, match=rf"{path}: actuator.mass_kgg: unknown key"):
        load_parameters(path)


def test_missing_key_is_named(tmp_path: Path) -> None:
    path = write_variant(tmp_path, lambda d: d["actuator"].pop("area_b_m2"))
    with pytest.raises(ParameterError, match=rf"{path}: actuator.area_b_m2: missing key"):
        load_parameters(path)


def test_wrong_type_is_named(tmp_path: Path) -> None:
    path = write_variant(tmp_path, lambda d: d["actuator"].update(mass_kg="ten"))
    with pytest.raises(ParameterError, match=r"actuator.mass_kg: expected a number, got str"):
        load_parameters(path)
    path = write_variant(tmp_path, lambda d: d["actuator"].update(mass_kg=True))
    with pytest.raises(ParameterError, match=r"actuator.mass_kg: expected a number, got bool"):
        load_parameters(path)
    path = write_variant(tmp_path, lambda d: d["load"].update(theta=4.0))
    with pytest.raises(ParameterError, match=r"load.theta: expected a list"):
        load_parameters(path)


def test_out_of_range_is_named(tmp_path: Path) -> None:
    path = write_variant(tmp_path, lambda d: d["actuator"].update(coulomb_friction_n=-5.0))
    with pytest.raises(ParameterError, match=r"actuator.coulomb_friction_n: -5.0 N is out of range"):
        load_parameters(path)
    path = write_variant(tmp_path, lambda d: d["load"]["basis"][0].update(kind="cubic"))
    with pytest.raises(ParameterError, match=r"load.basis\[0\].kind: 'cubic' is not one of"):
        load_parameters(path)


def test_inconsistent_values_are_named(tmp_path: Path) -> None:
    path = write_variant(tmp_path, lambda d: d["actuator"].update(volume_b0_m3=1e-4))
    with pytest.raises(ParameterError, match=r"actuator.volume_b0_m3: .* no chamber B volume"):
        load_parameters(path)
    path = write_variant(tmp_path, lambda d: d["actuator"].update(supply_delay_s=0.00215))
    with pytest.raises(ParameterError, match=r"actuator.supply_delay_s: must be a multiple"):
        load_parameters(path)
    path = write_variant(tmp_path, lambda d: d["load"].update(theta=[4.0]))
    with pytest.raises(ParameterError, match=r"load.theta: has 1 values for 2 basis terms"):
        load_parameters(path)


def test_yaml_syntax_error_and_missing_file_are_named(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("actuator:\n  mass_kg: [10\n")
    with pytest.raises(ParameterError, match=rf"{path}: <file>: invalid YAML"):
        load_parameters(path)
    with pytest.raises(ParameterError, match="cannot read"):
        load_parameters(tmp_path / "nope.yaml")


def test_a_key_given_twice_is_an_error_naming_the_key_and_both_lines(tmp_path: Path) -> None:
    """PyYAML keeps the last of two equal keys silently (a second ``faults:`` block of a
    scenario replaced the first); a file here names the key, the lines and the file."""
    path = tmp_path / "twice.yaml"
    path.write_text("actuator:\n  mass_kg: 1.2\n  mass_kg: 2.0\n")
    with pytest.raises(ParameterError, match=r"found the key 'mass_kg' twice \(first on line 2\)"
                       ) as err:
        load_parameters(path)
    assert f'in "{path}", line 3' in str(err.value)
    path.write_text("a: 1\nb: &m {x: 1}\nc:\n  <<: *m\n  x: 2\n")  # a merge is no repeat
    assert read_yaml(path) == {"a": 1, "b": {"x": 1}, "c": {"x": 2}}
    # nor a merge of a mapping that merges and overrides itself, when a mapping constructed
    # before it merges it in turn (that flattens it in place first: a check of the
    # flattened keys saw y twice)
    path.write_text("a:\n  m: &m {x: 1, y: 1}\n  n: {w: &n {<<: *m, y: 2}}\nb: {<<: *n}\n")
    assert read_yaml(path) == {"a": {"m": {"x": 1, "y": 1}, "n": {"w": {"x": 1, "y": 2}}},
                               "b": {"x": 1, "y": 2}}


def test_overrides_apply_and_are_validated() -> None:
    p = load_parameters(overrides=dict([parse_override("actuator.coulomb_friction_n=150")]))
    assert p.actuator.coulomb_friction_n == 150.0
    p = load_parameters(overrides={"load": {"theta": [5.0, 5.0]}})
    assert p.load.theta == (5.0, 5.0)
    with pytest.raises(ParameterError, match=r"<override>: actuator\.mass_kg: -1\.0 kg is out of range"):
        load_parameters(overrides={"actuator.mass_kg": -1})
    with pytest.raises(ParameterError, match=r"actuator\.massa: unknown key"):
        load_parameters(overrides={"actuator.massa": 1})
    with pytest.raises(ParameterError, match=r"nosection: unknown key"):
        load_parameters(overrides={"nosection.x": 1})
    with pytest.raises(ParameterError, match=r"section\.key=value"):
        parse_override("actuator.mass_kg")


def test_a_cross_field_error_an_override_caused_names_the_override() -> None:
    """An integration step of 0.3 ms makes the file's 2 ms valve delay "not a multiple":
    the error is on a key the override did not set, but the override is what to change
    (it once named the untouched default file); an inconsistency of the file's own stays
    the file's."""
    with pytest.raises(ParameterError, match=r"^--set: actuator\.supply_delay_s: must be a "
                       r"multiple of .*\(with simulation\.integration_step_s from --set; the "
                       r"file alone passes\)"):
        load_parameters(overrides={"simulation.integration_step_s": 0.0003},
                        override_source="--set")


@pytest.mark.parametrize(("override", "message"), [
    ({"actuator.command_timeout_s": 0.0005},
     r"actuator\.command_timeout_s: 0\.0005 s is not longer than the command period"),
    ({"actuator.supply_valve_cda_m2": 0.0}, r"actuator\.supply_valve_cda_m2: 0\.0 m\^2 is out "
                                             r"of range: must be above 0\.0"),
    ({"actuator.temperature_k": 1e-9}, r"actuator\.temperature_k: 1e-09 K is out of range: "
                                        r"must be at least 150\.0"),
    ({"controller.creep_horizon_s": 1e-6}, r"controller\.creep_horizon_s: 1e-06 s must be 0 "
                                            r"\(off\) or at least anticipation_s \(0\.01 s\)"),
])
def test_values_that_make_no_physical_sense_are_refused(override: dict[str, float],
                                                         message: str) -> None:
    """Accepted before, and each made bad control without saying why (a command timeout
    shorter than the command period closed the valves between every two commands)."""
    with pytest.raises(ParameterError, match=message):
        load_parameters(overrides=override)


def test_the_sample_period_must_be_the_buss() -> None:
    """The nodes tick on the DBC's ClutchPosition cycle, the observer integrates over
    sensor.sample_period_s: two periods put every sample off by their difference."""
    from ecu.contract import load_contract
    from ecu.core import EcuCore
    from ecu.node import EcuNode

    params = load_parameters(overrides={"sensor.sample_period_s": 0.0015})
    with pytest.raises(ParameterError, match=r"sensor\.sample_period_s: 0\.0015 s is not the "
                                             r"DBC's ClutchPosition cycle time \(0\.001 s\)"):
        EcuNode(EcuCore(params), load_contract())
