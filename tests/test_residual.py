"""The residual policy (``baselines.residual``): NF's command plus a bounded correction whose gate is
shut while the parents are at rest, so that there the closed loop is the navigation function's.

The MLPs here are random and strong (weights of unit scale, δ_max of 0.3 m/s and 3 rad/s): any
gate opening where it must stay shut changes the commands, so the bit-for-bit checks would see it.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import baselines
from baselines import POLICIES, make_policy
from baselines.nf_policy import NavigationFunctionPolicy
from baselines.policy_file import PolicyFileError, mlp_arrays, read_policy_arrays
from baselines.residual import (
    FEATURE_SIZE,
    GateOptions,
    MotionGate,
    ResidualPolicy,
    residual_file_arrays,
    slope_noise,
    slope_weights,
)
from formation_env import FollowerSpec, FormationSpec, RobotParams, leader_follower_v0
from formation_env.formation import PRESETS, preset

write_policy_npz = pytest.importorskip("baselines.rl.export", reason="the rl extra").write_policy_npz

FUZZ = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "12")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

#: every follower's only parent is the leader: with the leader stopped every parent is at rest
STAR = FormationSpec([FollowerSpec((0,), (-0.5, 0.4)), FollowerSpec((0,), (-0.5, -0.4)),
                      FollowerSpec((0,), (-1.0, 0.0))], name="star")


def random_arrays(seed: int = 0, hidden: int = 32, delta_max=(0.3, 3.0), gate: GateOptions | None = None) -> dict:
    rng = np.random.default_rng(seed)
    mlp = mlp_arrays([(rng.normal(0, 1, (hidden, FEATURE_SIZE)).astype(np.float32), np.zeros(hidden, np.float32)),
                      (rng.normal(0, 1, (2, hidden)).astype(np.float32), np.zeros(2, np.float32))])
    mlp.update(obs_norm=np.int64(0), env_json=np.str_("{}"), meta_json=np.str_("{}"))
    return residual_file_arrays(mlp, delta_max=delta_max, gate=gate or GateOptions())


@pytest.fixture(scope="module", params=[False, True], ids=["learned", "feedforward"])
def policy_path(tmp_path_factory, request):
    """A random strong residual, with and without the goal-velocity feedforward (R6–R8): the
    guarantee at rest must hold for both structures."""
    arrays = random_arrays(gate=GateOptions(feedforward=request.param))
    return write_policy_npz(arrays, tmp_path_factory.mktemp("residual") / "residual.npz")


def run(env, policy, seed, gates: list | None = None):
    """Actions of every step (followers in order) and the last infos of one episode; ``gates``
    collects a residual's per-follower gates of every step."""
    obs, infos = env.reset(seed=seed)
    policy.reset()
    actions = []
    while env.agents:
        a = policy(obs)
        actions.append(np.array([a[k] for k in sorted(a)]))
        if gates is not None:
            gates.append([policy.diagnostics[k]["gate"] for k in env.possible_agents])
        obs, _, _, _, infos = env.step(a)
    return np.array(actions), infos


# --- the guarantee: parents at rest, δ = 0, NF's closed loop bit for bit -----------------------

@FUZZ
@given(seed=st.integers(0, 10_000), latency=st.integers(0, 3), dynamics=st.sampled_from(["kinematic", "pymunk"]))
def test_with_the_parents_at_rest_the_closed_loop_is_nf_bit_for_bit(policy_path, seed, latency, dynamics):
    """Leader stopped, every parent the leader, random starts, no noise: the gate never opens, so
    every command of every step equals NF's exactly (δ = 0), in both worlds and with latency."""
    env = leader_follower_v0.parallel_env(formation=STAR, leader="stop", init="random", dynamics=dynamics,
                                          max_cycles=300, latency=latency)
    nf, _ = run(env, NavigationFunctionPolicy.for_env(env), seed)
    residual = ResidualPolicy.for_env(env, policy_path)
    res, _ = run(env, residual, seed)
    assert res.shape == nf.shape
    assert np.array_equal(res, nf)


@pytest.mark.parametrize("formation", PRESETS.names())
def test_every_preset_at_rest_in_formation_is_nf_bit_for_bit(policy_path, formation):
    """Leader stopped and the formation started in place: every robot is a parent at rest."""
    env = leader_follower_v0.parallel_env(formation=formation, leader="stop", init="formation",
                                          dynamics="kinematic", max_cycles=200)
    nf, _ = run(env, NavigationFunctionPolicy.for_env(env), 0)
    res, _ = run(env, ResidualPolicy.for_env(env, policy_path), 0)
    assert np.array_equal(res, nf)


def test_a_follower_whose_parent_is_the_stopped_leader_acts_as_nf_whatever_its_siblings_do(policy_path):
    """Triangle from a random start: follower_2's parent follower_1 moves (its gate opens), but
    follower_1 sees only the stopped leader, so its commands are NF's at every step."""
    env = leader_follower_v0.parallel_env(formation="triangle", leader="stop", init="random",
                                          dynamics="kinematic", max_cycles=300)
    nf, _ = run(env, NavigationFunctionPolicy.for_env(env), 5)
    policy = ResidualPolicy.for_env(env, policy_path)
    obs, _ = env.reset(seed=5)
    policy.reset()
    opened, t = 0, 0
    while env.agents:
        a = policy(obs)
        assert np.array_equal(a["follower_1"], nf[t, 0])
        opened += policy.diagnostics["follower_2"]["gate"] > 0
        obs, *_ = env.step(a)
        t += 1
    assert opened > 0  # the test would see a gate that never opens


@pytest.mark.parametrize("dynamics", ["kinematic", "pymunk"])
def test_with_noise_and_the_parents_at_rest_the_gate_stays_shut(policy_path, dynamics):
    """5 mm pose noise, 0.02 rad heading noise, one step of latency: the threshold (R4) sits 6 σ
    above the fitted speed's noise, so over 2 × 1200 steps × 3 followers the gate never opens and
    the commands stay NF's (the same noise draws: the env's own stream)."""
    env = leader_follower_v0.parallel_env(formation=STAR, leader="stop", init="random", dynamics=dynamics,
                                          max_cycles=1200, pose_noise=0.005, heading_noise=0.02, latency=1)
    for seed in (0, 1):
        nf, _ = run(env, NavigationFunctionPolicy.for_env(env), seed)
        res, _ = run(env, ResidualPolicy.for_env(env, policy_path), seed)
        assert np.array_equal(res, nf)


def test_a_moving_leader_opens_the_gate_and_the_correction_acts(policy_path):
    env = leader_follower_v0.parallel_env(formation="triangle", leader="straight", init="formation",
                                          dynamics="kinematic", max_cycles=200)
    policy = ResidualPolicy.for_env(env, policy_path)
    obs, _ = env.reset(seed=0)
    policy.reset()
    gates, deltas = [], []
    while env.agents:
        a = policy(obs)
        d = policy.diagnostics["follower_1"]
        gates.append(d["gate"])
        deltas.append(d["delta"])
        obs, *_ = env.step(a)
    gates = np.array(gates)
    assert np.all(gates[:GateOptions().window - 1] == 0.0)  # too few samples yet: shut
    # open on (nearly) every step once the window is full; the strong random correction makes the
    # follower's own motion large, which raises the threshold (R4'), so the gate need not be wide open
    assert np.mean(gates[40:] > 0.0) > 0.9 and gates.max() == 1.0
    assert np.abs(np.array(deltas)[40:]).max() > 0.01
    bound = np.array([0.3, 3.0])
    assert np.all(np.abs(np.array(deltas)) <= bound + 1e-6)


# --- the gate's estimate and threshold ----------------------------------------------------------

def test_the_slope_weights_fit_a_line_and_the_noise_formula_matches_them():
    w = slope_weights(20)
    t = np.arange(20)
    assert math.isclose(float(w @ (3.0 * t + 7.0)), 3.0, rel_tol=1e-12)
    assert math.isclose(float(w @ np.ones(20)), 0.0, abs_tol=1e-15)
    # the slope's standard deviation per second with unit noise, eq. (R3): ‖w‖ / Δt
    assert math.isclose(slope_noise(20, 0.05), float(np.linalg.norm(w)) / 0.05, rel_tol=1e-12)


def test_a_parent_moving_at_a_known_velocity_is_measured_in_the_follower_frame():
    """A follower at rest, a leader parent moving at (0.1, −0.05) m/s: the gate reads exactly that."""
    robot = RobotParams()
    gate = MotionGate(1, robot, 0.05)
    obs = np.zeros((1, 16))
    obs[0, 0], obs[0, 3] = 1.0, 1.0
    out = None
    for t in range(25):
        obs[0, 1], obs[0, 2] = 0.5 + 0.1 * 0.05 * t, 0.2 - 0.05 * 0.05 * t
        out = gate.update(np.array([0]), obs)
    assert np.allclose(out["velocity"][0, 0], (0.1, -0.05, 0.0), atol=1e-12)
    assert out["gate"][0] == 1.0
    assert math.isclose(out["motion"][0], math.hypot(0.1, 0.05), rel_tol=1e-9)


@given(window=st.integers(3, 40), speed=st.floats(0.03, 0.3), moving=st.integers(1, 80))
@settings(max_examples=40, deadline=None)
def test_the_gate_shuts_at_most_one_window_after_the_parent_stops(window, speed, moving):
    """The delay of ``docs/residual.md`` ("late to shut") is bounded by the window: once the last
    ``W`` samples are of a parent at rest the fitted velocity is 0 and the gate is shut, exactly;
    it opens within the window after a start fast enough to clear the threshold."""
    gate = MotionGate(1, RobotParams(), 0.05, options=GateOptions(window=window))
    obs = np.zeros((1, 16))
    obs[0, 0], obs[0, 3] = 1.0, 1.0
    x, opened, shut = 0.5, [], []
    for t in range(window + moving + window + 2):
        if window <= t < window + moving:
            x += speed * 0.05
        obs[0, 1] = x
        out = gate.update(np.array([0]), obs)
        (opened if t < window + moving else shut).append(float(out["gate"][0]))
    assert all(g == 0.0 for g in shut[window - 1:])  # W samples at rest: shut
    if moving >= window and speed >= 0.02:  # a whole window of motion, twice the 0.01 m/s floor
        assert opened[-1] == 1.0


@given(pose=st.floats(0.0, 0.02), heading=st.floats(0.0, 0.1), window=st.integers(3, 60),
       kappa=st.floats(1.0, 10.0))
@settings(max_examples=50, deadline=None)
def test_the_threshold_is_kappa_standard_deviations_of_the_fitted_speed(pose, heading, window, kappa):
    """Eq. (R4) for a follower at rest (no own-motion term), by hand."""
    options = GateOptions(window=window, kappa=kappa)
    gate = MotionGate(1, RobotParams(), 0.05, pose_noise=pose, heading_noise=heading, options=options)
    obs = np.zeros((1, 16))
    obs[0, [0, 3]] = 1.0
    obs[0, 1:3] = (0.3, 0.4)
    obs[0, 5:7] = (-0.6, 0.8)
    for _ in range(window):
        out = gate.update(np.array([0]), obs)
    d = RobotParams().d
    sigma = math.sqrt(2 * pose**2 + heading**2 * (0.5**2 + 2 * d * d))
    expected = max(0.01, kappa * slope_noise(window, 0.05) * (sigma + math.sqrt(2) * heading * 1.0))
    assert math.isclose(out["threshold"][0], expected, rel_tol=1e-9)
    assert out["gate"][0] == 0.0


@pytest.mark.parametrize("bad", [{"window": 2}, {"window": 2.5}, {"kappa": 0.0}, {"kappa": math.nan},
                                 {"floor": -1.0}, {"own": -0.1}])
def test_bad_gate_options_name_the_option(bad):
    with pytest.raises(ValueError, match="gate"):
        GateOptions(**bad)


# --- batch, files, registry ---------------------------------------------------------------------

def test_batch_equals_one_policy_per_env(policy_path):
    """The vector env's batch, with resets, against a policy per env on the same observations."""
    n = 6
    venv = leader_follower_v0.vector_env(n, formation="wedge", leader="random", init="random", max_cycles=80)
    single = leader_follower_v0.parallel_env(formation="wedge", dynamics="kinematic")
    batch = ResidualPolicy.for_env(single, policy_path)
    ones = [ResidualPolicy.for_env(single, policy_path) for _ in range(n)]
    for p in ones:
        p.reset()
    obs, _ = venv.reset(seed=3)
    fresh = np.ones(n, dtype=bool)
    agents = single.possible_agents
    for t in range(200):
        a = batch.batch(obs, fresh)
        for i, p in enumerate(ones):
            if fresh[i] and t > 0:
                p.reset()
            b = p({k: obs[i, j] for j, k in enumerate(agents)})
            assert np.array_equal(a[i], np.array([b[k] for k in agents]))
        obs, _, term, trunc, _ = venv.step(a)
        fresh = term | trunc
    assert fresh.any() or t == 199


_RESIDUAL_KEYS = {
    "features": np.str_("residual_v9"),
    "gate_window": np.int64(1),
    "gate_kappa": np.float64(-1.0),
    "gate_floor": np.float64(np.nan),
    "nf_json": np.str_("[1, 2]"),
    "action_low": np.array([-0.1, -1.0], np.float32),
    "obs_size": np.int64(16),
    "output": np.str_("tanh"),
    "format": np.str_("formation_env.mlp_policy"),
}


@pytest.mark.parametrize("key", sorted(_RESIDUAL_KEYS))
def test_every_bad_residual_key_is_a_policy_file_error_naming_it(tmp_path, key):
    arrays = random_arrays()
    arrays[key] = _RESIDUAL_KEYS[key]
    path = write_policy_npz(arrays, tmp_path / "bad.npz")
    env = leader_follower_v0.parallel_env(formation="triangle")
    with pytest.raises(PolicyFileError, match=repr(key) if key != "format" else "residual"):
        ResidualPolicy.for_env(env, path)


@pytest.mark.parametrize("key", ["gate_window", "gate_kappa", "gate_floor", "W0", "features"])
def test_a_missing_residual_key_is_a_policy_file_error_naming_it(tmp_path, key):
    arrays = random_arrays()
    del arrays[key]
    path = write_policy_npz(arrays, tmp_path / "bad.npz")
    with pytest.raises(PolicyFileError, match=key):
        ResidualPolicy.for_env(leader_follower_v0.parallel_env(), path)


def test_bad_nf_options_in_the_file_name_nf_json(tmp_path):
    arrays = random_arrays()
    arrays["nf_json"] = np.str_('{"clearance": "wide"}')
    path = write_policy_npz(arrays, tmp_path / "bad.npz")
    with pytest.raises(PolicyFileError, match="nf_json"):
        ResidualPolicy.for_env(leader_follower_v0.parallel_env(), path)


def test_make_policy_reads_a_residual_file_and_the_registry_names_it(policy_path):
    env = leader_follower_v0.parallel_env(formation="diamond")
    assert isinstance(make_policy(str(policy_path), env), ResidualPolicy)
    assert isinstance(POLICIES["residual"](env, path=policy_path), ResidualPolicy)
    assert "residual" in POLICIES
    if not baselines.SHIPPED_RESIDUAL.exists():
        with pytest.raises(PolicyFileError, match="residual"):
            POLICIES["residual"](env)


def test_a_residual_file_records_its_gate_and_bound(policy_path):
    arrays = read_policy_arrays(policy_path)
    assert int(arrays["gate_window"]) == GateOptions().window
    assert np.array_equal(arrays["action_high"], np.array([0.3, 3.0], np.float32))


def test_a_bad_observation_names_the_follower_and_changes_nothing(policy_path):
    env = leader_follower_v0.parallel_env(formation="triangle", leader="circle", dynamics="kinematic")
    policy = ResidualPolicy.for_env(env, policy_path)
    obs, _ = env.reset(seed=0)
    policy.reset()
    bad = dict(obs)
    bad["follower_2"] = np.full(16, np.nan, np.float32)
    with pytest.raises(ValueError, match="follower_2"):
        policy(bad)
    twin = ResidualPolicy.for_env(env, policy_path)
    twin.reset()
    assert np.array_equal(policy(obs)["follower_1"], twin(obs)["follower_1"])


# --- formation-general training -----------------------------------------------------------------

general = pytest.importorskip("baselines.rl.general", reason="the rl extra")


@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=30, deadline=None)
def test_random_formations_are_valid_and_served_by_the_law(seed):
    formation = general.random_formation(np.random.default_rng(seed))
    assert 2 <= formation.n_followers <= 5
    NavigationFunctionPolicy(formation, RobotParams())  # raises if the law cannot serve it
    points = [(0.0, 0.0)] + [f.desired for f in formation.followers]
    gaps = [math.dist(a, b) for i, a in enumerate(points) for b in points[i + 1:]]
    assert min(gaps) >= 0.35 - 1e-12


def test_the_general_task_draws_its_members_from_its_seed_within_the_ranges():
    a, b = general.GeneralTask(seed=4).members(), general.GeneralTask(seed=4).members()
    assert [m.to_dict() for m in a] == [m.to_dict() for m in b]
    assert [m.formation.name for m in a][:len(PRESETS.names())] == list(PRESETS.names())
    for m in a:
        for key, value in m.robot.items():
            low, high = general.ROBOT_RANGES[key]
            assert low <= value <= high
        assert (m.pose_noise, m.heading_noise) in general.NOISE_CHOICES and m.latency in general.LATENCY_CHOICES
    assert [m.to_dict() for m in general.GeneralTask(seed=5).members()] != [m.to_dict() for m in a]


def test_the_residual_training_env_with_zero_corrections_is_the_navigation_function():
    """ResidualVecEnv with a = 0: every env receives u_NF, so its errors equal NF's batch on the
    same vector env (seeded alike), and terminal observations are features."""
    from baselines.rl.vec_env import VectorFollowerVecEnv

    kwargs = dict(formation="diamond", leader="circle", init="random", max_cycles=30)
    venv = general.residual_single_env(VectorFollowerVecEnv(env_kwargs=kwargs, n_envs=3), preset("diamond"),
                                       (0.3, 3.0))
    venv.seed(7)
    venv.reset()
    twin = leader_follower_v0.vector_env(3, **kwargs)
    obs, _ = twin.reset(seed=7)
    nf = [NavigationFunctionPolicy.for_env(leader_follower_v0.parallel_env(formation="diamond")) for _ in range(3)]
    agents = list(preset("diamond").agents)
    for _ in range(40):
        _, _, dones, infos = venv.step(np.zeros((venv.num_envs, 2), np.float32))
        actions = np.array([[nf[i]({a: obs[i, j] for j, a in enumerate(agents)})[a] for a in agents]
                            for i in range(3)])
        obs, _, term, trunc, twin_infos = twin.step(actions)
        for i in np.flatnonzero(term | trunc):
            nf[i].reset()
        mine = general._local_errors(venv)
        theirs = twin_infos.get("final_info", twin_infos)["local_error"].reshape(-1)
        assert np.allclose(mine, theirs, atol=1e-6)
        for r in np.flatnonzero(dones):
            assert infos[r]["terminal_observation"].shape == (FEATURE_SIZE,)


def test_train_residual_general_writes_a_residual_policy_that_any_formation_loads(tmp_path, capsys):
    from formation_env.apps.cli import main

    out = tmp_path / "run"
    argv = ["train", "--algo", "residual", "--formation", "general", "--random-formations", "1",
            "--timesteps", "600", "--n-envs", "6", "--n-steps", "16", "--batch-size", "256", "--n-epochs", "1",
            "--max-cycles", "20", "--eval-every", "300", "--eval-episodes", "0", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    import json

    config = json.loads((out / "config.json").read_text())
    assert config["task"]["formation"] == "general" and len(config["task"]["members"]) == len(PRESETS.names()) + 1
    assert config["delta_max"] == [0.3, 2.5] and "--algo residual" in config["command"]
    assert config["feedforward"] is True and "--feedforward" in config["command"]
    assert int(read_policy_arrays(out / "policy.npz")["gate_feedforward"]) == 1
    curve = (out / "eval_curve.csv").read_text().splitlines()
    assert curve[0].startswith("timesteps,eval_error_m") and len(curve) >= 3
    for name in PRESETS.names():
        policy = make_policy(str(out / "policy.npz"), leader_follower_v0.parallel_env(formation=name))
        assert isinstance(policy, ResidualPolicy)


def test_train_residual_records_the_gate_window_it_trained_with(tmp_path):
    """The gate of the learning env and of the file are the window given: the policy loaded from
    the file thresholds with that window's noise (eq. R3), as during training."""
    from formation_env.apps.cli import main

    out = tmp_path / "run"
    argv = ["train", "--algo", "residual", "--formation", "triangle", "--gate-window", "10", "--leader-mix",
            "default", "--timesteps", "200", "--n-envs", "4", "--n-steps", "16", "--batch-size", "64",
            "--n-epochs", "1", "--max-cycles", "20", "--eval-episodes", "0", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    arrays = read_policy_arrays(out / "policy.npz")
    assert int(arrays["gate_window"]) == 10
    policy = make_policy(str(out / "policy.npz"), leader_follower_v0.parallel_env(formation="triangle"))
    assert policy.gate_options.window == 10
    assert policy.core.gate.noise == pytest.approx(slope_noise(10, 0.05))


@pytest.mark.parametrize("argv, message", [
    (["--algo", "residual", "--delta-max", "0.1"], "--delta-max"),
    (["--algo", "residual", "--delta-max", "0.1,nan"], "--delta-max"),
    (["--algo", "residual", "--history", "2"], "history"),
    (["--formation", "general", "--no-vector"], "vector env"),
    (["--algo", "residual", "--dynamics", "pymunk"], "vector env"),
    (["--formation", "general", "--random-formations", "-1"], "random-formations"),
    (["--leader-mix", "fast"], "--leader-mix fast needs --formation general"),
    (["--algo", "residual", "--gate-window", "2"], "--gate-window"),
])
def test_train_refuses_bad_residual_and_general_options(tmp_path, capsys, argv, message):
    from formation_env.apps.cli import main

    assert main(["train", *argv, "--timesteps", "10", "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert message in capsys.readouterr().err


def test_the_fast_leader_mix_adds_faster_programs_and_keeps_the_members():
    """``--leader-mix fast`` draws the default programs and the faster ones, and changes nothing
    else of the task: the same formations, robots, noise and latency from the same seed."""
    from baselines.rl.tasks import DEFAULT_LEADERS, FAST_LEADERS, LEADER_MIXES, mixed_leader

    assert LEADER_MIXES["fast"][:len(DEFAULT_LEADERS)] == DEFAULT_LEADERS
    fast_v = [choice.kwargs.get("v", 0.0) for choice, _ in FAST_LEADERS]
    assert max(fast_v) > max(choice.kwargs.get("v", 0.0) for choice, _ in DEFAULT_LEADERS)
    assert max(fast_v) <= RobotParams().v_max
    default, fast = general.GeneralTask(seed=2), general.GeneralTask(seed=2, leaders="fast")
    strip = [{k: v for k, v in m.to_dict().items() if k != "leaders"} for m in default.members()]
    assert strip == [{k: v for k, v in m.to_dict().items() if k != "leaders"} for m in fast.members()]
    assert {m.leaders for m in fast.members()} == {"fast"} and fast.to_dict()["leaders"] == "fast"
    # the fast mixture's leader draws one of its 18 programs per reset, faster ones among them
    env = leader_follower_v0.parallel_env(formation="triangle", leader=mixed_leader("fast"), max_cycles=5)
    speeds = set()
    for seed in range(60):
        env.reset(seed=seed)
        _, _, _, _, infos = env.step({a: np.zeros(2, np.float32) for a in env.agents})
        speeds.add(round(float(next(iter(infos.values()))["leader_input"][0]), 3))
    assert max(speeds) > 0.15
    with pytest.raises(ValueError, match="leader mix 'slow'"):
        mixed_leader("slow")
    with pytest.raises(ValueError, match="leader mix"):
        general.GeneralTask(leaders="slow")


def test_random_formations_where_the_law_collides_are_drawn_again():
    """Seed 1's first random formation collides under NF in its screening episodes; the screened
    task draws another, whose screening episodes are clean."""
    raw = general.GeneralTask(seed=1, screen_episodes=0).members()[len(PRESETS.names())].formation
    screened = general.GeneralTask(seed=1).members()[len(PRESETS.names())].formation
    assert general.nf_collides(raw, 0, 4)
    assert raw.followers != screened.followers
    assert not any(general.nf_collides(screened, attempt, 4) for attempt in (1,))


@pytest.mark.skipif(not baselines.SHIPPED_RESIDUAL.exists(), reason="no shipped residual policy")
def test_the_shipped_residual_records_how_it_was_made_and_serves_every_preset():
    import json

    arrays = read_policy_arrays(baselines.SHIPPED_RESIDUAL)
    meta = json.loads(str(arrays["meta_json"]))
    command = meta["config"]["command"]
    assert command.startswith("formation-env train") and "--algo residual" in command
    assert "--formation general" in command and "--seed 2" in command and "--norm-reward" in command
    assert meta["config"]["versions"]["stable-baselines3"] and meta["config"]["torch_threads"] == 1
    assert json.loads(str(arrays["env_json"]))["formation"] == "general"
    assert "/tmp" not in str(arrays["meta_json"])
    for name in PRESETS.names():
        env = leader_follower_v0.parallel_env(formation=name, leader="circle", dynamics="kinematic", max_cycles=50)
        policy = make_policy("residual", env)
        obs, _ = env.reset(seed=0)
        policy.reset()
        while env.agents:
            actions = policy(obs)
            assert all(np.all(np.isfinite(a)) for a in actions.values())
            obs, *_ = env.step(actions)


def test_an_observation_of_the_leader_frame_layout_is_refused_naming_the_follower(policy_path):
    """Two v0 observations end to end (32 entries = the leader-frame layout with 4 neighbour
    slots) are not a parent-mode observation: the residual acts on the paper's goals only."""
    env = leader_follower_v0.parallel_env(formation="triangle", init="random")
    obs, _ = env.reset(seed=0)
    policy = make_policy(str(policy_path), env)
    agent = env.agents[0]
    with pytest.raises(ValueError, match=agent):
        policy({**obs, agent: np.concatenate([obs[agent], obs[agent]])})
    assert all(np.all(np.isfinite(a)) for a in policy(obs).values())


def test_the_residual_policy_refuses_an_env_of_leader_frame_goals():
    """It acts on the paper's goals (v0's 16-entry prefix, parent-frame chart goals): in a
    leader-shape env it would silently hold the wrong shape, so it says what it needs."""
    from formation_env import leader_follower_v1

    with pytest.raises(ValueError, match="shape='parent'"):
        make_policy("residual", leader_follower_v1.parallel_env(formation="column"))
    policy = make_policy("residual", leader_follower_v1.parallel_env(formation="column", shape="parent"))
    assert policy is not None
