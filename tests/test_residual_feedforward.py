"""The residual's feedforward (eqs. R6–R8 of ``docs/residual.md``): the goal's velocity from the
parents' fitted motion, and the command that moves the output point with it.

Spec: for a formation moving rigidly, the goal velocity read from each parent is the true velocity
of the follower's goal; the command moves the output point at exactly that velocity; inside the
residual it is gated (shut with the parents at rest, ``tests/test_residual.py``) and bounded by
``δ_max``; in closed loop on a steady circle it removes most of the navigation function's lag.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from baselines.nf_policy import NavigationFunctionPolicy
from baselines.policy_file import mlp_arrays, read_policy_arrays
from baselines.residual import (
    FEATURE_SIZE,
    GateOptions,
    ResidualPolicy,
    feedforward_command,
    goal_velocity,
    residual_file_arrays,
)
from formation_env import leader_follower_v0
from formation_env.leaders import Circle
from formation_env.observation import GOAL, HEADING, MASK, OBS_SIZE, REF, SLOT_SIZE

write_policy_npz = pytest.importorskip("baselines.rl.export", reason="the rl extra").write_policy_npz

FUZZ = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "40")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow])
coord = st.floats(-2.0, 2.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
speed = st.floats(-0.5, 0.5, allow_nan=False)


def rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


J = np.array([[0.0, -1.0], [1.0, 0.0]])


@FUZZ
@given(follower=st.tuples(coord, coord, angle), parents=st.lists(st.tuples(coord, coord, angle), min_size=1,
       max_size=2), lead=angle, goal=st.tuples(coord, coord), centre=st.tuples(coord, coord), v=st.tuples(speed, speed),
       omega=st.floats(-1.0, 1.0, allow_nan=False), spin=st.floats(-3.0, 3.0, allow_nan=False))
def test_a_rigid_motion_gives_the_goals_true_velocity(follower, parents, lead, goal, centre, v, omega, spin):
    """Every point x of a formation moving rigidly has the velocity V + Ω J (x − c). The parents'
    fitted motion (their reference points' velocities and turn rates, in the follower's frame) and
    the goal offsets (in the leader's frame, heading ``lead``) give the follower's goal exactly that
    velocity: one parent aligned with the leader (R6), or two parents (R6'), whose own headings and
    turn rates — a parent spinning on the spot at ``spin`` — do not move a two-parent goal."""
    p, theta = np.array(follower[:2]), follower[2]
    g, c, V = np.array(goal), np.array(centre), np.array(v)
    if len(parents) == 2 and math.hypot(parents[0][0] - parents[1][0], parents[0][1] - parents[1][1]) < 1e-3:
        return  # two parents in one place: no formation
    obs = np.zeros((1, OBS_SIZE))
    velocity = np.zeros((1, 2, 3))
    to_follower = rot(-theta)
    for k, (x, y, phi) in enumerate(parents):
        r = np.array([x, y])
        phi = lead if len(parents) == 1 else phi  # one parent: the goal is fixed in its frame
        base = k * SLOT_SIZE
        obs[0, base + MASK] = 1.0
        obs[0, base + REF:base + REF + 2] = to_follower @ (r - p)
        obs[0, base + HEADING:base + HEADING + 2] = (math.cos(phi - theta), math.sin(phi - theta))
        obs[0, base + GOAL:base + GOAL + 2] = rot(-lead) @ (g - r)  # the desired offset, leader's frame
        velocity[0, k, :2] = to_follower @ (V + omega * J @ (r - c))
        velocity[0, k, 2] = omega if len(parents) == 1 else omega + spin
    gx, gy, rate = goal_velocity(obs, velocity)
    expected = to_follower @ (V + omega * J @ (g - c))
    assert gx[0] == pytest.approx(expected[0], abs=1e-9)
    assert gy[0] == pytest.approx(expected[1], abs=1e-9)
    assert rate[0] == pytest.approx(omega, abs=1e-9)


@FUZZ
@given(gv=st.tuples(speed, speed), rate=st.floats(-1.0, 1.0, allow_nan=False), lag=st.floats(0.0, 2.0),
       turn=st.floats(-1.0, 1.0, allow_nan=False), d=st.floats(0.01, 0.2))
def test_the_command_moves_the_output_point_with_the_goal_turned_to_now(gv, rate, lag, turn, d):
    """(R7)–(R8): the output point of a unicycle moves as ṗ = (v, d ω) in its own frame, so the
    command is the goal velocity turned by what the formation turned during the estimate's age and
    back by the follower's own rotation since the observation, with its lateral part over d."""
    obs = np.zeros((1, OBS_SIZE))
    obs[0, MASK] = 1.0
    obs[0, HEADING] = 1.0  # zero goal offset: ġ is the parent's velocity
    velocity = np.array([[[gv[0], gv[1], rate], [0.0, 0.0, 0.0]]])
    u = feedforward_command(obs, velocity, np.array([turn]), lag, d)
    now = rot(rate * lag - turn) @ np.array(gv)
    assert u[0, 0] == pytest.approx(now[0], abs=1e-12)
    assert u[0, 1] * d == pytest.approx(now[1], abs=1e-12)
    assert np.hypot(u[0, 0], u[0, 1] * d) == pytest.approx(math.hypot(*gv), abs=1e-12)


def zero_correction_file(tmp_path, feedforward: bool, delta_max=(0.3, 2.5), relay: bool = False):
    """A residual whose learned term is zero: the correction is the feedforward alone (or nothing);
    ``relay``: the gate of eq. R5'."""
    hidden = 8
    mlp = mlp_arrays([(np.ones((hidden, FEATURE_SIZE), np.float32), np.zeros(hidden, np.float32)),
                      (np.zeros((2, hidden), np.float32), np.zeros(2, np.float32))])
    mlp.update(obs_norm=np.int64(0), env_json=np.str_("{}"), meta_json=np.str_("{}"))
    arrays = residual_file_arrays(mlp, delta_max=delta_max, gate=GateOptions(feedforward=feedforward, relay=relay))
    return write_policy_npz(arrays, tmp_path / f"ff_{int(feedforward)}_{int(relay)}.npz")


def episode(env, policy, seed=0):
    obs, _ = env.reset(seed=seed)
    policy.reset()
    errors, deltas = [], []
    while env.agents:
        a = policy(obs)
        if isinstance(policy, ResidualPolicy):
            deltas.append([policy.diagnostics[k]["delta"] for k in sorted(a)])
        obs, _, _, _, infos = env.step(a)
        errors.append([infos[k]["local_error"] for k in sorted(infos)])
    return np.array(errors), np.array(deltas)


def test_on_a_steady_circle_the_feedforward_removes_most_of_the_laws_lag(tmp_path):
    """Triangle on the 0.2 m/s circle (radius 1 m), started in formation: the navigation function
    trails by about 0.1 m; with the goal's velocity fed forward the steady error (last 20 s) is below
    a quarter of it, and every step's correction stays within δ_max."""
    env = leader_follower_v0.parallel_env(formation="triangle", leader=Circle(v=0.2, radius=1.0),
                                          init="formation", dynamics="kinematic", max_cycles=1200)
    nf, _ = episode(env, NavigationFunctionPolicy.for_env(env))
    ff, deltas = episode(env, ResidualPolicy.for_env(env, zero_correction_file(tmp_path, True)))
    off, off_deltas = episode(env, ResidualPolicy.for_env(env, zero_correction_file(tmp_path, False)))
    steady = slice(-400, None)
    assert nf[steady].mean() > 0.05
    assert ff[steady].mean() < 0.25 * nf[steady].mean()
    assert np.array_equal(off, nf) and np.all(off_deltas == 0.0)  # no feedforward, zero MLP: NF itself
    assert np.all(np.abs(deltas[..., 0]) <= 0.3 + 1e-6) and np.all(np.abs(deltas[..., 1]) <= 2.5 + 1e-6)
    assert np.abs(deltas[..., 0]).max() > 0.1  # the feedforward acted


def test_a_file_without_the_key_has_no_feedforward(tmp_path):
    path = zero_correction_file(tmp_path, False)
    arrays = dict(read_policy_arrays(path))
    arrays.pop("gate_feedforward")
    path = write_policy_npz(arrays, tmp_path / "old.npz")
    env = leader_follower_v0.parallel_env(formation="triangle")
    assert ResidualPolicy.for_env(env, path).gate_options.feedforward is False


@pytest.mark.parametrize("value", [2, -1])
def test_a_bad_feedforward_key_is_refused_naming_it(tmp_path, value):
    from baselines.policy_file import PolicyFileError

    arrays = dict(read_policy_arrays(zero_correction_file(tmp_path, True)))
    arrays["gate_feedforward"] = np.int64(value)
    path = write_policy_npz(arrays, tmp_path / "bad.npz")
    with pytest.raises(PolicyFileError, match="gate_feedforward"):
        ResidualPolicy.for_env(leader_follower_v0.parallel_env(formation="triangle"), path)


def test_feedforward_must_be_a_bool():
    with pytest.raises(TypeError, match="feedforward"):
        GateOptions(feedforward=1)


def test_train_records_no_feedforward_and_refuses_it_outside_the_residual(tmp_path):
    from formation_env.apps.cli import main

    out = tmp_path / "run"
    argv = ["train", "--algo", "residual", "--formation", "triangle", "--no-feedforward", "--timesteps", "200",
            "--n-envs", "4", "--n-steps", "16", "--batch-size", "64", "--n-epochs", "1", "--max-cycles", "20",
            "--eval-episodes", "0", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    assert int(read_policy_arrays(out / "policy.npz")["gate_feedforward"]) == 0
    import json

    config = json.loads((out / "config.json").read_text())
    assert config["feedforward"] is False and "--no-feedforward" in config["command"]
    assert main(["train", "--algo", "ppo", "--feedforward", "--timesteps", "10", "--out", str(tmp_path / "x"),
                 "--quiet"]) == 2


def test_nf_ff_est_is_the_residual_with_the_feedforward_alone(tmp_path):
    """The registered analytic follower ``nf+ff_est`` is the residual structure with a zero learned
    term: the same commands, step for step, as a residual file whose MLP outputs zero."""
    from baselines import make_policy

    env = leader_follower_v0.parallel_env(formation="diamond", leader="random", init="random", dynamics="kinematic",
                                          max_cycles=300, pose_noise=0.002, latency=1)
    mine, _ = episode(env, make_policy("nf+ff_est", env), seed=3)
    theirs, _ = episode(env, ResidualPolicy.for_env(env, zero_correction_file(tmp_path, True, relay=True)), seed=3)
    assert np.array_equal(mine, theirs)
    assert make_policy("nf+ff_est", env).label == "nf+ff_est"
    with pytest.raises(ValueError, match="shape"):
        make_policy("nf+ff_est", __import__("formation_env").leader_follower_v1.parallel_env())


def test_the_v2_features_carry_the_feedforward_and_the_threshold_and_v1_files_still_act(tmp_path):
    """``residual_v2`` appends u_ff (as shares of the limits) and τ (in units of 0.1 m/s) to the 25
    entries of ``residual_v1``, which stay as they were; a v1 file builds v1 features."""
    from baselines.residual import VELOCITY_UNIT, features

    rng = np.random.default_rng(0)
    obs, u, gate = rng.normal(size=(5, OBS_SIZE)), rng.normal(size=(5, 2)), rng.uniform(size=5)
    velocity, ff, tau = rng.normal(size=(5, 2, 3)), rng.normal(size=(5, 2)), rng.uniform(0.01, 0.1, 5)
    v1 = features(obs, u, gate, velocity, 0.5, 6.0, "residual_v1")
    v2 = features(obs, u, gate, velocity, 0.5, 6.0, "residual_v2", ff, tau)
    assert v1.shape == (5, 25) and v2.shape == (5, 28) and np.array_equal(v2[:, :25], v1)
    assert np.allclose(v2[:, 25], ff[:, 0] / 0.5) and np.allclose(v2[:, 26], ff[:, 1] / 6.0)
    assert np.allclose(v2[:, 27], tau / VELOCITY_UNIT)
    with pytest.raises(ValueError, match="feedforward"):
        features(obs, u, gate, velocity, 0.5, 6.0, "residual_v2")
    # a file of the first layout: 25 inputs, read as such
    hidden = 4
    mlp = mlp_arrays([(rng.normal(size=(hidden, 25)).astype(np.float32), np.zeros(hidden, np.float32)),
                      (rng.normal(size=(2, hidden)).astype(np.float32), np.zeros(2, np.float32))])
    mlp.update(obs_norm=np.int64(0), env_json=np.str_("{}"), meta_json=np.str_("{}"))
    arrays = residual_file_arrays(mlp, delta_max=(0.2, 2.5), gate=GateOptions())
    arrays.update(features=np.str_("residual_v1"), obs_size=np.int64(25))
    env = leader_follower_v0.parallel_env(formation="triangle", leader="straight", dynamics="kinematic",
                                          max_cycles=60)
    policy = ResidualPolicy.for_env(env, write_policy_npz(arrays, tmp_path / "v1.npz"))
    errors, deltas = episode(env, policy)
    assert policy.core.layout == "residual_v1" and np.abs(deltas).max() > 0  # it acted on 25 features


def test_the_residual_learns_with_small_noise_and_steps_by_default():
    """``--algo residual`` resolves PPO's learning rate to 5e-4 and the initial log std to −2.5
    (the learned term starts beside a strong controller); given values win; plain PPO keeps its own."""
    import argparse

    from baselines.rl.runs import hyperparameters, log_std_init
    from baselines.rl.train import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    residual = parser.parse_args(["--algo", "residual"])
    params = hyperparameters(residual)
    assert params["learning_rate"] == 5e-4 and params["policy_kwargs"]["log_std_init"] == -2.5
    given = parser.parse_args(["--algo", "residual", "--lr", "0.001", "--log-std-init", "-1"])
    assert hyperparameters(given)["learning_rate"] == 0.001 and log_std_init(given) == -1.0
    ppo = parser.parse_args(["--algo", "ppo"])
    assert hyperparameters(ppo)["learning_rate"] == 1.5e-3 and log_std_init(ppo) == -1.0


@FUZZ
@given(data=st.data(), n=st.integers(1, 6))
def test_the_feedforward_is_finite_for_any_finite_observation(data, n):
    """Random finite observations and velocities, parents coincident or not, goals equal or not: the
    goal velocity and the command are finite (no division by a zero distance or offset leaks out)."""
    values = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
    obs = np.array(data.draw(st.lists(st.lists(values, min_size=OBS_SIZE, max_size=OBS_SIZE), min_size=n,
                                      max_size=n)))
    obs[:, MASK] = 1.0
    obs[:, SLOT_SIZE + MASK] = np.array(data.draw(st.lists(st.sampled_from([0.0, 1.0]), min_size=n, max_size=n)))
    if data.draw(st.booleans()):  # coincident parents and equal goals
        obs[:, SLOT_SIZE + REF:SLOT_SIZE + REF + 2] = obs[:, REF:REF + 2]
        obs[:, SLOT_SIZE + GOAL:SLOT_SIZE + GOAL + 2] = obs[:, GOAL:GOAL + 2]
    velocity = np.array(data.draw(st.lists(values, min_size=6 * n, max_size=6 * n))).reshape(n, 2, 3)
    gx, gy, rate = goal_velocity(obs, velocity)
    u = feedforward_command(obs, velocity, np.zeros(n), 0.5, 0.04)
    assert np.isfinite(gx).all() and np.isfinite(gy).all() and np.isfinite(rate).all() and np.isfinite(u).all()
