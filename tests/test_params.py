from __future__ import annotations

import json

import pytest

from writing_rl.errors import ParameterError
from writing_rl.sim.params import (
    FINGER_JOINTS,
    SimParams,
    load_params,
    params_from_dict,
    save_params,
)


def test_defaults_are_the_papers_gains():
    p = SimParams()
    assert p.hand.kp == (33.90,) * len(FINGER_JOINTS)
    assert p.hand.kd == (2.63,) * len(FINGER_JOINTS)
    assert p.physics.control_hz == 250 and p.physics.policy_hz == 50
    assert p.physics.substeps_per_policy == 10


@pytest.mark.parametrize(
    ("data", "names"),
    [
        ({"pen": {"radius": 0.0}}, ["pen.radius", "0.0", "[0.001, 0.015]"]),
        ({"pen": {"radius": -0.01}}, ["pen.radius", "-0.01"]),
        ({"hand": {"kp": -1.0}}, ["hand.kp", "-1.0"]),
        ({"hand": {"kd": [2.63] * 7 + [-0.1]}}, ["hand.kd", "-0.1"]),
        ({"pen": {"pad_friction": 7.0}}, ["pen.pad_friction", "7.0", "3.0"]),
        ({"pen": {"tip_friction": -0.1}}, ["pen.tip_friction"]),
        ({"pen": {"colour": "red"}}, ["pen.colour", "unknown"]),
        ({"arm": {}}, ["arm", "unknown"]),
        ({"hand": {"kp": [1.0, 2.0]}}, ["hand.kp", "2 values"]),
        ({"physics": {"timestep": 0.003}}, ["physics.control_hz"]),
        ({"pen": {"grasp_height": 0.2, "length": 0.1}}, ["pen.grasp_height"]),
        ({"tactile": {"dead_taxels": [200]}}, ["tactile.dead_taxels", "200"]),
        ({"pen": {"mass": "heavy"}}, ["pen.mass", "number"]),
    ],
)
def test_invalid_parameters_name_key_value_and_range(data, names):
    with pytest.raises(ParameterError) as err:
        params_from_dict(data)
    for name in names:
        assert name in str(err.value)


def test_json_round_trip_and_single_number_gains(tmp_path):
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"hand": {"kp": 40.0}, "pen": {"radius": 0.005}}))
    p = load_params(path)
    assert p.hand.kp == (40.0,) * 8 and p.pen.radius == 0.005 and p.hand.kd == (2.63,) * 8
    save_params(p, tmp_path / "q.json")
    assert load_params(tmp_path / "q.json") == p


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(ParameterError, match="not found"):
        load_params(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ParameterError, match="bad.json"):
        load_params(bad)
    bad.write_text(json.dumps({"pen": {"radius": 0}}))
    with pytest.raises(ParameterError, match=r"bad.json: pen.radius"):
        load_params(bad)


def test_replace_validates():
    p = SimParams().replace(pen={"mass": 0.02})
    assert p.pen.mass == 0.02 and p.pen.radius == SimParams().pen.radius
    with pytest.raises(ParameterError, match="pen.mass"):
        SimParams().replace(pen={"mass": 5.0})
