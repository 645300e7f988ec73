"""Policy files (``.npz``): every array checked on load, every bad file one clear error type.

A damaged or tampered file raises :class:`baselines.PolicyFileError` (a ``ValueError``) naming
the file and the key, never ``BadZipFile``, ``EOFError``, ``KeyError`` or ``IndexError``, and
never loads into a policy that sends NaN or out-of-range commands. The fuzz corrupts the shipped
file in many ways, byte by byte and array by array.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from baselines import SHIPPED_POLICY, PolicyFileError, make_policy
from baselines.learned import NumpyMLPPolicy
from formation_env import leader_follower_v0

FUZZ = settings(
    max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")), deadline=None, suppress_health_check=[HealthCheck.too_slow]
)


def shipped_arrays() -> dict[str, np.ndarray]:
    with np.load(SHIPPED_POLICY, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


SHIPPED = shipped_arrays()
SHIPPED_BYTES = SHIPPED_POLICY.read_bytes()


def write(folder: Path, arrays: dict, name: str = "t.npz") -> Path:
    path = Path(folder) / name
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def with_changes(**changes) -> dict:
    arrays = dict(SHIPPED)
    for key, value in changes.items():
        if value is None:
            arrays.pop(key)
        else:
            arrays[key] = value
    return arrays


def observation() -> dict[str, np.ndarray]:
    env = leader_follower_v0.parallel_env()
    obs, _ = env.reset(seed=1)
    return obs


def assert_sound(policy: NumpyMLPPolicy) -> None:
    """A policy that loaded acts finitely and within its own bounds on a real observation."""
    actions = policy(observation())
    for a in actions.values():
        assert a.dtype == np.float32 and np.all(np.isfinite(a))
        assert np.all(a >= policy.action_low) and np.all(a <= policy.action_high)


# --- whole-file damage ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "content, what",
    [
        (SHIPPED_BYTES[: len(SHIPPED_BYTES) // 2], "truncated"),
        (SHIPPED_BYTES[:100], "truncated at its start"),
        (b"", "empty"),
        (b"not a zip archive at all\n", "text"),
        (b"\x93NUMPY" + b"\x00" * 40, "a broken .npy header"),
    ],
)
def test_a_damaged_file_is_a_policy_file_error_naming_it(tmp_path, content, what):
    path = tmp_path / "t.npz"
    path.write_bytes(content)
    with pytest.raises(PolicyFileError, match="t.npz"):
        NumpyMLPPolicy.load(path)
    with pytest.raises(ValueError, match="t.npz"):  # the type the callers already catch
        make_policy(str(path), leader_follower_v0.parallel_env())


def test_a_single_npy_array_and_a_directory_and_a_missing_file_are_refused(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros(3))
    (tmp_path / "d.npz").mkdir()
    for path in (tmp_path / "a.npy", tmp_path / "d.npz", tmp_path / "missing.npz"):
        with pytest.raises(PolicyFileError, match=path.name):
            NumpyMLPPolicy.load(path)
    with pytest.raises(PolicyFileError, match="no learned policy"):
        make_policy(str(tmp_path / "d.npz"), leader_follower_v0.parallel_env())


def test_pickled_arrays_are_refused_not_unpickled(tmp_path):
    path = write(tmp_path, with_changes(meta_json=np.array([{"x": 1}], dtype=object)))
    with pytest.raises(PolicyFileError, match="pickle"):
        NumpyMLPPolicy.load(path)


# --- tampered arrays: each one of issue 13's cases ---------------------------------------------
W2, b2 = SHIPPED["W2"], SHIPPED["b2"]
CASES = {
    "missing W1": (with_changes(W1=None), "'W1' is missing"),
    "missing history": (with_changes(history=None), "'history' is missing"),
    "missing format": (with_changes(format=None), "'format' is missing"),
    "n_layers 0": (with_changes(n_layers=np.int64(0)), "'n_layers' must be an integer in \\[1"),
    "n_layers 2": (with_changes(n_layers=np.int64(2)), "'W1' must have shape \\(2, 128\\)"),
    "n_layers 4": (with_changes(n_layers=np.int64(4)), "'W3' is missing"),
    "n_layers float": (with_changes(n_layers=np.float64(3.0)), "'n_layers' must be one integer"),
    "history 1.5": (with_changes(history=np.float64(1.5)), "'history' must be one integer"),
    "history 2": (with_changes(history=np.int64(2)), "'W0' must have shape \\(128, 32\\)"),
    "history bool": (with_changes(history=np.bool_(True)), "'history' must be one integer"),
    "obs_size 0": (with_changes(obs_size=np.int64(0)), "'obs_size' must be an integer in \\[1"),
    "NaN weight": (with_changes(W1=np.where(np.eye(128, dtype=bool), np.nan, SHIPPED["W1"]).astype(np.float32)),
                   "'W1' must be finite"),
    "inf bias": (with_changes(b0=np.full(128, np.inf, dtype=np.float32)), "'b0' must be finite"),
    "1-output last layer": (with_changes(W2=W2[:1], b2=b2[:1]), "'W2' must have shape \\(2, 128\\)"),
    "(1,) bias": (with_changes(b2=b2[:1]), "'b2' must have shape \\(2,\\)"),
    "scalar bias": (with_changes(b1=np.float32(0.0)), "'b1' must have shape \\(128,\\)"),
    "transposed weights": (with_changes(W0=SHIPPED["W0"].T.copy()), "'W0' must have shape"),
    "1-D weights": (with_changes(W1=SHIPPED["W1"][0]), "'W1' must be a 2-D weight matrix"),
    "broken chain": (with_changes(W1=SHIPPED["W1"][:, :64].copy()), "'W1' must have shape \\(128, 128\\)"),
    "float64 weights": (with_changes(W0=SHIPPED["W0"].astype(np.float64)), "'W0' must be float32"),
    "integer weights": (with_changes(W0=SHIPPED["W0"].astype(np.int32)), "'W0' must be float32"),
    "string weights": (with_changes(W0=np.array("W")), "'W0' must be float32"),
    "extra layer": (with_changes(W3=W2, b3=b2), "'W3' is a layer beyond n_layers = 3"),
    "low > high": (with_changes(action_low=np.float32([0.6, -6.0])), "'action_low' must be ≤ action_high"),
    "NaN bound": (with_changes(action_high=np.float32([np.nan, 6.0])), "'action_high' must be finite"),
    "3 bounds": (with_changes(action_high=np.float32([0.5, 6.0, 1.0])), "'action_high' must have shape \\(2,\\)"),
    "integer bounds": (with_changes(action_low=np.int64([-1, -6])), "'action_low' must hold floating-point"),
    "bad format": (with_changes(format=np.str_("other")), "'format' must be 'formation_env.mlp_policy'"),
    "format version 2": (with_changes(format_version=np.int64(2)), "'format_version' must be an integer in"),
    "bad activation": (with_changes(activation=np.str_("gelu")), "'activation' must be one of"),
    "bad output": (with_changes(output=np.str_("softmax")), "'output' must be one of"),
    "activation array": (with_changes(activation=np.array(["tanh", "relu"])), "'activation' must be one string"),
    "NaN mean_clip": (with_changes(mean_clip=np.float64(np.nan)), "'mean_clip' must be finite or \\+inf"),
    "zero mean_clip": (with_changes(mean_clip=np.float64(0.0)), "'mean_clip' must be > 0"),
    "obs_norm 2": (with_changes(obs_norm=np.int64(2)), "'obs_norm' must be an integer in \\[0, 1\\]"),
    "obs_norm without stats": (with_changes(obs_norm=np.int64(1)), "'obs_mean' is missing"),
    "negative variance": (
        with_changes(obs_norm=np.int64(1), obs_mean=np.zeros(16), obs_var=-np.ones(16), obs_eps=np.float64(1e-8),
                     obs_clip=np.float64(10.0)), "'obs_var' must be ≥ 0"),
    "zero eps and variance": (
        with_changes(obs_norm=np.int64(1), obs_mean=np.zeros(16), obs_var=np.zeros(16), obs_eps=np.float64(0.0),
                     obs_clip=np.float64(10.0)), "'obs_eps' must be > 0"),
    "short mean": (
        with_changes(obs_norm=np.int64(1), obs_mean=np.zeros(15), obs_var=np.ones(16), obs_eps=np.float64(1e-8),
                     obs_clip=np.float64(10.0)), "'obs_mean' must have shape \\(16,\\)"),
    "bad env json": (with_changes(env_json=np.str_("{not json")), "'env_json' must be JSON"),
    "meta json list": (with_changes(meta_json=np.str_("[1, 2]")), "'meta_json' must be a JSON object"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_every_tampered_array_is_a_policy_file_error_naming_the_file_and_key(tmp_path, case):
    arrays, message = CASES[case]
    path = write(tmp_path, arrays)
    with pytest.raises(PolicyFileError, match=message) as err:
        NumpyMLPPolicy.load(path)
    assert str(path) in str(err.value)


def test_the_untouched_shipped_arrays_load_and_act_soundly(tmp_path):
    policy = NumpyMLPPolicy.load(write(tmp_path, dict(SHIPPED)))
    assert_sound(policy)
    assert policy.history == 1 and policy.obs_size == 16 and not policy.obs_norm


def test_huge_finite_weights_give_a_value_error_not_a_nan_command(tmp_path):
    """float32 weights cannot overflow one layer, but a deep stack of them can: say so."""
    n = 40
    arrays = with_changes(n_layers=np.int64(n), W0=np.full((16, 16), 3e38, np.float32), b0=np.zeros(16, np.float32))
    for i in range(1, n):
        rows = 2 if i == n - 1 else 16
        arrays[f"W{i}"], arrays[f"b{i}"] = np.full((rows, 16), 3e38, np.float32), np.zeros(rows, np.float32)
    arrays["activation"] = np.str_("relu")
    policy = NumpyMLPPolicy.load(write(tmp_path, arrays))
    obs = {a: np.abs(o) + 1.0 for a, o in observation().items()}
    with pytest.raises(ValueError, match="non-finite"):
        policy(obs)


# --- the fuzz: corrupt the shipped file in many ways --------------------------------------------
junk_values = st.one_of(
    st.just(np.float64(np.nan)),
    st.just(np.float32(np.inf)),
    st.just(np.int64(0)),
    st.just(np.int64(-1)),
    st.integers(-3, 300).map(np.int64),
    st.floats(allow_nan=True, allow_infinity=True).map(np.float64),
    st.just(np.bool_(True)),
    st.just(np.complex128(1 + 2j)),
    st.just(np.str_("tanh")),
    st.just(np.str_("")),
    st.just(np.zeros(0, np.float32)),
    st.just(np.zeros((2, 2), np.float32)),
    st.just(np.array([1, 2], dtype=np.uint8)),
    st.just(np.array(["a", "b"])),
)


@st.composite
def tampered(draw) -> dict:
    arrays = dict(SHIPPED)
    keys = sorted(arrays)
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(keys + ["W3", "b3"]))
        action = draw(st.sampled_from(("drop", "junk", "reshape", "nan", "dtype", "scale", "extend")))
        value = arrays.get(key, W2)
        if action == "drop":
            arrays.pop(key, None)
        elif action == "junk":
            arrays[key] = draw(junk_values)
        elif action == "reshape" and value.size > 1:
            arrays[key] = value.reshape(-1)[: draw(st.integers(0, value.size - 1))]
        elif action == "nan" and value.dtype.kind == "f" and value.size:
            bad = value.copy().reshape(-1)
            bad[draw(st.integers(0, bad.size - 1))] = draw(st.sampled_from((np.nan, np.inf, -np.inf)))
            arrays[key] = bad.reshape(value.shape)
        elif action == "dtype" and value.dtype.kind in "fiu":
            with np.errstate(all="ignore"):  # inf to int: whatever the cast gives
                arrays[key] = value.astype(draw(st.sampled_from((np.float16, np.float64, np.int64, np.int8, np.bool_))))
        elif action == "scale" and value.dtype.kind in "fiu":
            with np.errstate(all="ignore"):  # in float64, then cast back: an unsigned −1 is whatever the cast gives
                arrays[key] = (value.astype(np.float64) * draw(st.sampled_from((-1, 0, 2, 1e30)))).astype(value.dtype)
        elif action == "extend" and value.ndim >= 1:
            arrays[key] = np.concatenate([value, value[:1]])
    return arrays


@FUZZ
@given(arrays=tampered())
def test_tampered_arrays_never_load_into_an_unsound_policy(arrays):
    with tempfile.TemporaryDirectory() as folder:
        path = write(Path(folder), arrays)
        try:
            policy = NumpyMLPPolicy.load(path)
        except PolicyFileError as err:
            assert str(path) in str(err)
            assert "key '" in str(err) or "not a readable" in str(err), err
        else:
            try:
                assert_sound(policy)
            except ValueError as err:  # huge but finite weights: refused at inference, never NaN
                assert "non-finite" in str(err)


@FUZZ
@given(data=st.data())
def test_damaged_bytes_never_give_anything_but_a_policy_file_error_or_a_sound_policy(data):
    raw = bytearray(SHIPPED_BYTES)
    how = data.draw(st.sampled_from(("truncate", "flip", "splice", "random")))
    if how == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    elif how == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            raw[data.draw(st.integers(0, len(raw) - 1))] ^= data.draw(st.integers(1, 255))
    elif how == "splice":
        at = data.draw(st.integers(0, len(raw)))
        raw = raw[:at] + bytearray(data.draw(st.binary(min_size=1, max_size=64))) + raw[at:]
    else:
        raw = bytearray(data.draw(st.binary(max_size=2048)))
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "t.npz"
        path.write_bytes(bytes(raw))
        try:
            policy = NumpyMLPPolicy.load(path)
        except PolicyFileError as err:
            assert str(path) in str(err)
        else:
            try:
                assert_sound(policy)
            except ValueError as err:
                assert "non-finite" in str(err)


# --- the command line -------------------------------------------------------------------------
@pytest.mark.parametrize("content", [SHIPPED_BYTES[:1000], b""])
def test_compare_with_a_bad_policy_file_prints_the_message_and_exits_non_zero(tmp_path, content):
    path = tmp_path / "t.npz"
    path.write_bytes(content)
    run = subprocess.run(
        [sys.executable, "-m", "formation_env.apps.cli", "compare", "--policy", str(path), "--seeds", "1",
         "--no-plots", "--quiet", "--out", str(tmp_path / "out")],
        capture_output=True, text=True, env={**os.environ, "MPLBACKEND": "Agg"},
    )
    assert run.returncode != 0
    assert "Traceback" not in run.stderr and str(path) in run.stderr, run.stderr


def test_a_policy_file_error_reaching_main_is_a_message(tmp_path, capsys, monkeypatch):
    """``formation_env.apps.cli.main`` turns any PolicyFileError of a subcommand into a message."""
    import formation_env.apps.cli as cli

    def bad(args):
        raise PolicyFileError(f"{tmp_path / 'x.npz'}: key 'W0' is missing")

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    parser.set_defaults(func=bad)
    for action in parser._subparsers._group_actions[0].choices.values():
        action.set_defaults(func=bad)
    assert cli.main(["demo"]) == 2
    assert "key 'W0' is missing" in capsys.readouterr().err


def test_the_shipped_file_records_what_the_loader_checks():
    meta = json.loads(str(SHIPPED["env_json"]))
    assert meta["formation"] == "triangle"
    assert int(SHIPPED["n_layers"]) == 3 and SHIPPED["history"].dtype.kind == "i"
