"""Property-based tests (hypothesis): every input to the parameter loader, the recording
loader, the training settings and the controller either works or raises the project's error
type, never another exception, and no input changes the file it was read from (issue 21)."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calibration.recordings import load_recording
from writing_rl.errors import InhandError
from writing_rl.learn.config import TrainConfig, make_config
from writing_rl.learn.evaluate import SHIPPED
from writing_rl.sim.params import SimParams, load_params, params_from_dict, params_to_dict

FAST = settings(
    max_examples=40,
    database=None,
    derandomize=True,  # the same examples every run: a failure reproduces
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

json_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
)
json_values = st.recursive(
    json_scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
NOMINAL = params_to_dict(SimParams())
SECTIONS = sorted(NOMINAL)


@st.composite
def parameter_data(draw):
    """A parameter file's data: mostly real sections and keys with fuzzed values."""
    data = {}
    for section in draw(st.lists(st.sampled_from([*SECTIONS, "bogus"]), max_size=3)):
        keys = sorted(NOMINAL.get(section, {"x": 0}))
        fields = draw(st.lists(st.sampled_from([*keys, "bogus"]), max_size=3))
        data[section] = {k: draw(json_values) for k in fields}
    return draw(st.one_of(st.just(data), json_values))


@FAST
@given(data=parameter_data())
def test_the_parameter_loader_works_or_raises_its_error(data):
    try:
        params = params_from_dict(data)
    except InhandError:
        return
    assert isinstance(params, SimParams)


@FAST
@given(raw=st.binary(max_size=64) | parameter_data().map(lambda d: json.dumps(d).encode()))
def test_a_parameter_file_works_or_raises_its_error_and_is_not_changed(tmp_path, raw):
    path = tmp_path / "params.json"
    path.write_bytes(raw)
    try:
        load_params(path)
    except InhandError:
        pass
    assert path.read_bytes() == raw


arrays = st.one_of(
    st.builds(
        np.asarray,
        st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=6),
    ),
    st.integers(-5, 300).map(np.asarray),
    st.text(max_size=6).map(np.asarray),
    st.lists(st.text(max_size=4), max_size=3).map(lambda v: np.asarray(v, dtype=str)),
    st.tuples(st.integers(0, 12), st.integers(0, 9)).map(lambda s: np.zeros(s)),
)


@st.composite
def recordings(draw):
    """A recording's arrays: a valid joint response with some entries fuzzed or dropped."""
    n = draw(st.integers(2, 12))
    t = np.arange(n) / 250.0
    data = {
        "kind": np.asarray(draw(st.sampled_from(["joint_response", "tactile_press", "x"]))),
        "t": t,
        "q_cmd": np.zeros((n, 8)),
        "q": np.zeros((n, 8)),
        "joint_names": np.asarray(
            ["f1_mcp", "f1_pip", "f2_spread", "f2_mcp", "f2_pip", "f3_spread", "f3_mcp", "f3_pip"]
        ),
        "rate_hz": np.asarray(250.0),
        "signal": np.asarray("step"),
        "force": np.zeros((n, 128)),
        "voltage": np.zeros((n, 128)),
        "finger": np.asarray(draw(st.sampled_from(["f1", "f9"]))),
        "meta": np.asarray(draw(st.sampled_from(["{}", "[", "1", '{"a": 1}']))),
    }
    for key in draw(st.lists(st.sampled_from(sorted(data)), max_size=3, unique=True)):
        if draw(st.booleans()):
            del data[key]
        else:
            data[key] = draw(arrays)
    return data


@FAST
@given(data=recordings())
def test_the_recording_loader_works_or_raises_its_error(tmp_path, data):
    path = tmp_path / "rec.npz"
    np.savez(path, **data)
    before = path.read_bytes()
    try:
        load_recording(path)
    except InhandError:
        pass
    assert path.read_bytes() == before


@FAST
@given(raw=st.binary(max_size=200))
def test_any_bytes_as_a_recording_raise_its_error(tmp_path, raw):
    path = tmp_path / "rec.npz"
    path.write_bytes(b"PK\x03\x04" + raw if raw[:1] == b"\x00" else raw)
    with pytest.raises(InhandError):
        load_recording(path)


SETTINGS = [f.name for f in dataclasses.fields(TrainConfig) if f.name != "preset"]
setting_values = st.one_of(
    json_scalars,
    st.integers(-3, 5000),
    st.floats(-2.0, 2.0),
    st.lists(st.sampled_from(["circle_small", "line", "bogus"]), max_size=3).map(tuple),
)


@FAST
@given(overrides=st.dictionaries(st.sampled_from(SETTINGS), setting_values, max_size=4))
def test_the_training_settings_work_or_raise_their_error(overrides):
    try:
        config = make_config("default", **overrides)
    except InhandError:
        return
    assert isinstance(config, TrainConfig)


@pytest.fixture(scope="module")
def controller(tmp_path_factory):
    from writing_rl.deploy.controller import Controller
    from writing_rl.deploy.export import export

    root = tmp_path_factory.mktemp("fuzz_export")
    shutil.copy(SHIPPED, root / "policy.torchrl")
    shutil.copy(SHIPPED.parent / "config.json", root / "config.json")
    export(root / "policy.torchrl", root / "export")
    return Controller(root / "export", "onnx")


values = st.floats(allow_nan=True, allow_infinity=True, width=64) | st.floats(-1.0, 1.0)


def _vector(n: int):
    return st.one_of(
        st.lists(values, min_size=n, max_size=n).map(np.asarray),
        st.lists(values, min_size=0, max_size=n + 2).map(np.asarray),
        st.just("text"),
    )


@settings(max_examples=30, deadline=None, database=None, derandomize=True)
@given(
    taxel=st.tuples(st.integers(0, 2), st.integers(0, 127), values),
    q=_vector(8),
    wrist_q=_vector(3),
    zdot=values,
    target=_vector(5),
    voltages=st.booleans(),
)
def test_the_controller_works_or_raises_its_error_for_any_frame(
    controller, taxel, q, wrist_q, zdot, target, voltages
):
    controller.reset(np.full(8, 0.5), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    taxels = np.zeros((3, 128))
    taxels[taxel[0], taxel[1]] = taxel[2]
    try:
        out = controller.step(taxels, q, wrist_q, zdot, target, voltages=voltages)
    except InhandError:
        return
    assert np.isfinite(out.finger_targets).all() and np.isfinite(out.wrist_command)
