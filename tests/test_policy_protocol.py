"""Every policy has one shape (:class:`baselines.policy.Policy`), one registry and one decoder.

* every registered policy is a :class:`Policy` (the runtime protocol), built by a classmethod
  ``for_env`` (every class of ``baselines`` that has a ``for_env`` has it as a classmethod: the
  learned policy's was an instance method), and answers every agent after ``reset``;
* a user's policy registered with one line runs through ``make_policy`` and ``compare``
  (the README's "Extending: a policy");
* the one observation decoder (:mod:`baselines.observations`) reads what the env wrote: the
  parents the true poses give, the formation's goals, the last command.
"""

from __future__ import annotations

import importlib
import inspect
import math
import os
import pkgutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import baselines
from baselines import POLICIES, SHIPPED_POLICY, Policy, make_policy
from baselines.observations import (
    MASK_THRESHOLD,
    Observation,
    Parent,
    decode_observation,
    observed_parents,
    parents_from_poses,
)
from baselines.policy import factory
from formation_env import leader_follower_v0
from formation_env.formation import PRESETS, preset
from formation_env.observation import MASK, OBS_SIZE, SLOT_SIZE
from formation_env.registry import Registry

FUZZ = settings(
    max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")), deadline=None, suppress_health_check=[HealthCheck.too_slow]
)

#: every name the command line and the applications offered before the registry, the residual and the filtered ones
NAMES = ("nf", "ll", "ll+ff", "lpsi", "lpsi+ff", "zero", "random", "learned", "residual", "ppo_general",
         "nf+ff_est", "nf+filter", "ll+filter", "lpsi+filter", "learned+filter", "nf+ff_est+filter",
         "residual+filter", "ppo_general+filter")


def triangle_env(neighbours=0):
    return leader_follower_v0.parallel_env(dynamics="kinematic", init="random", max_cycles=20, neighbours=neighbours)


# --- the registry ------------------------------------------------------------------------------
def test_policies_is_the_registry_of_every_policy_name():
    assert isinstance(POLICIES, Registry) and POLICIES.kind == "policy"
    assert set(POLICIES) == set(NAMES) and sorted(POLICIES) == sorted(NAMES)
    for name in NAMES:
        assert POLICIES.entry(name).summary  # every entry says what it is


@pytest.mark.parametrize("name", NAMES)
def test_every_registered_policy_is_a_policy_built_by_a_classmethod_and_answers_every_agent(name):
    env = triangle_env(baselines.policy_neighbours(name))
    policy = POLICIES[name](env, seed=1)
    assert isinstance(policy, Policy), type(policy)
    assert isinstance(inspect.getattr_static(type(policy), "for_env"), classmethod)
    assert isinstance(policy.label, str) and policy.label
    obs, infos = env.reset(seed=2)
    policy.reset(seed=2)
    for _ in range(3):
        actions = policy(obs, infos)
        assert set(actions) == set(env.agents)
        for agent, a in actions.items():
            assert a.dtype == np.float32 and a.shape == (2,) and env.action_space(agent).contains(a), (agent, a)
        assert set(policy.diagnostics) <= set(env.agents)
        obs, _, _, _, infos = env.step(actions)


def _policy_classes() -> list[type]:
    """Every class defined in a module of ``baselines`` (without the optional ``rl`` extras) that
    has a ``for_env``."""
    found = []
    for info in pkgutil.walk_packages(baselines.__path__, "baselines."):
        try:
            module = importlib.import_module(info.name)
        except ImportError:  # an optional extra (sb3, ray) that is not installed
            continue
        for _, cls in inspect.getmembers(module, inspect.isclass):
            if cls.__module__ == module.__name__ and hasattr(cls, "for_env"):
                found.append(cls)
    return found


def test_for_env_is_a_classmethod_of_every_policy_class():
    classes = _policy_classes()
    names = {cls.__name__ for cls in classes}
    assert {"NavigationFunctionPolicy", "SeparationSeparationPolicy", "SeparationBearingPolicy", "ZeroPolicy",
            "RandomPolicy", "NumpyMLPPolicy"} <= names
    for cls in classes:
        assert isinstance(inspect.getattr_static(cls, "for_env"), classmethod), cls


def test_the_learned_policy_is_built_like_every_other_from_the_env_and_its_file():
    env = triangle_env()
    a = baselines.NumpyMLPPolicy.for_env(env, SHIPPED_POLICY)
    b = baselines.NumpyMLPPolicy.load(SHIPPED_POLICY).bind_env(env)
    c = make_policy("learned", env)
    obs, _ = env.reset(seed=0)
    for policy in (a, b, c):
        policy.reset()
    expected = a(obs)
    for other in (b, c):
        got = other(obs)
        assert all(got[k].tobytes() == expected[k].tobytes() for k in expected)
    with pytest.raises(ValueError, match="line"):  # the formation check of bind_env, through for_env
        baselines.NumpyMLPPolicy.for_env(leader_follower_v0.parallel_env(formation="line"), SHIPPED_POLICY)


def test_make_policy_forwards_the_seed_and_the_options():
    env = triangle_env()
    obs, _ = env.reset(seed=0)
    one, two, other = (make_policy("random", env, seed=s) for s in (5, 5, 6))
    a, b, c = one(obs), two(obs), other(obs)
    assert all(a[k].tobytes() == b[k].tobytes() for k in a) and any(a[k].tobytes() != c[k].tobytes() for k in a)
    assert make_policy("nf", env, ridge_delta=0.2).options.ridge_delta == 0.2
    assert make_policy("ll+ff", env).privileged and not make_policy("ll", env).privileged
    assert make_policy(SHIPPED_POLICY, env).label == "learned"  # a path, not only a str


@pytest.mark.parametrize("name", ["telepathy", "", "NF", None, 3])
def test_an_unknown_policy_is_a_value_error_listing_the_known_ones(name):
    with pytest.raises(ValueError, match=r"unknown policy .*'nf'.*\.npz path"):
        make_policy(name, triangle_env())


def test_a_taken_name_cannot_be_registered_again():
    with pytest.raises(ValueError, match="policy 'nf' is already registered"):
        POLICIES.register("nf", factory(baselines.ZeroPolicy))
    assert POLICIES["nf"](triangle_env()).label == "nf"


def test_the_shipped_policy_is_read_when_it_is_made(monkeypatch, tmp_path):
    monkeypatch.setattr(baselines, "SHIPPED_POLICY", tmp_path / "nowhere.npz")
    with pytest.raises(baselines.PolicyFileError, match="no learned policy at .*nowhere.npz"):
        make_policy("learned", triangle_env())


# --- extending: a user's own policy ------------------------------------------------------------
class Creep:
    """Forward at a constant speed: a user's own policy in a dozen lines."""

    label = "creep"

    def __init__(self, agents: list[str], speed: float) -> None:
        self.agents, self.speed, self.diagnostics = list(agents), speed, {}

    @classmethod
    def for_env(cls, env, speed: float = 0.05) -> Creep:
        return cls(env.possible_agents, speed)

    def reset(self, seed: int | None = None) -> None:
        pass

    def __call__(self, observations, infos=None):
        return {agent: np.array((self.speed, 0.0), dtype=np.float32) for agent in observations}


@pytest.fixture
def creep():
    POLICIES.register("creep", factory(Creep), summary="forward at 5 cm/s")  # the one line
    yield
    POLICIES.unregister("creep")


def test_a_policy_registered_with_one_line_runs_through_make_policy_and_compare(creep):
    from formation_env.apps.compare import Suite, run_compare

    env = triangle_env()
    policy = make_policy("creep", env, speed=0.02)
    assert isinstance(policy, Policy) and policy.speed == 0.02
    assert "creep" in sorted(POLICIES)
    tiny = Suite("tiny", ("stop",), ("formation",), 1, 10, ())
    report = run_compare(["creep", "zero"], suite=tiny, out_dir=None, workers=1, progress=False, plots=False)
    assert report.policies == ["creep", "zero"] and len(report.episodes) == 2
    rows = {row["policy"]: row for row in report.by_policy}
    # creeping forward from the formation moves the followers off their goals; standing still does not
    assert rows["creep"]["mean_error_mean"] > 1e-3 > rows["zero"]["mean_error_mean"]


def test_an_unregistered_policy_is_gone(creep):
    POLICIES.unregister("creep")
    with pytest.raises(ValueError, match="unknown policy 'creep'"):
        make_policy("creep", triangle_env())
    POLICIES.register("creep", factory(Creep))  # for the fixture's teardown


# --- the one observation decoder ---------------------------------------------------------------
@FUZZ
@given(formation=st.sampled_from(PRESETS.names()), seed=st.integers(0, 10_000), steps=st.integers(0, 5))
def test_the_decoder_reads_what_the_env_wrote_from_the_true_poses(formation, seed, steps):
    env = leader_follower_v0.parallel_env(formation=formation, dynamics="kinematic", init="random", max_cycles=20)
    spec = env.unwrapped.spec
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    space = env.action_space(env.possible_agents[0])
    actions = {}
    for _ in range(steps):
        if not env.agents:
            break
        actions = {a: rng.uniform(space.low, space.high).astype(np.float32) for a in env.agents}
        obs, *_ = env.step(actions)
    poses = env.unwrapped.poses()
    for k, agent in enumerate(env.possible_agents, start=1):
        n = len(spec.formation.parents(k))
        decoded = decode_observation(agent, obs[agent], n)
        assert decoded == decode_observation(agent, obs[agent])  # the masks say what the formation says
        assert isinstance(decoded, Observation) and list(decoded.parents) == observed_parents(agent, obs[agent], n)
        assert all(isinstance(p, Parent) for p in decoded.parents) and len(decoded.parents) == n
        truth = parents_from_poses(poses, spec.formation, spec.robot.d, k)
        for seen, true in zip(decoded.parents, truth):
            assert seen == pytest.approx(true, abs=1e-5)  # float32 observations
        goals = [tuple(np.float32(v) for v in offset) for offset in spec.formation.desired_offsets(k)]
        assert [tuple(np.float32(v) for v in g) for g in decoded.goals] == goals
        if steps:
            assert decoded.last_action == pytest.approx(tuple(float(v) for v in actions[agent]), abs=1e-6)
        assert math.hypot(*decoded.parents[0][2:]) == pytest.approx(1.0, abs=1e-5)  # a heading: cos² + sin² = 1


@FUZZ
@given(values=st.lists(st.floats(-2.0, 2.0, width=32), min_size=OBS_SIZE, max_size=OBS_SIZE),
       masks=st.tuples(st.sampled_from((0.0, 0.2, 0.5, 0.6, 1.0)), st.sampled_from((0.0, 0.5, 1.0))),
       n=st.sampled_from((None, 1, 2)))
def test_the_decoder_answers_or_names_the_follower_on_any_vector(values, masks, n):
    obs = np.array(values, dtype=np.float32)
    obs[MASK], obs[SLOT_SIZE + MASK] = masks
    marked = tuple(m > MASK_THRESHOLD for m in masks)
    valid = marked in ((True, False), (True, True)) if n is None else marked == tuple(s < n for s in range(2))
    if not valid:
        with pytest.raises(ValueError, match="follower_7.*mask"):
            decode_observation("follower_7", obs, n)
        if n is not None:
            with pytest.raises(ValueError, match="follower_7.*mask"):
                observed_parents("follower_7", obs, n)
        return
    decoded = decode_observation("follower_7", obs, n)
    assert len(decoded.parents) == sum(marked) == len(decoded.goals)
    assert decoded.parents[0] == Parent(*(float(v) for v in obs[1:5]))
    assert decoded.masks == tuple(float(m) for m in obs[[MASK, SLOT_SIZE + MASK]])


@pytest.mark.parametrize("n", [0, 3, 1.0, "2", True])
def test_a_parent_count_the_observation_cannot_hold_is_a_value_error(n):
    obs, _ = triangle_env().reset(seed=0)
    for decode in (observed_parents, decode_observation):
        with pytest.raises(ValueError, match="follower_1 must have 1 to 2 parents"):
            decode("follower_1", obs["follower_1"], n)


def test_parents_from_poses_is_the_decoders_noise_free_twin_on_a_hand_worked_pose():
    # the leader at the origin facing +x; follower 1 at (-0.5, 0) facing +y: its output point is
    # (-0.5, d); the leader's centre is (0.5, -d) away in world axes, (-d, -0.5) in its frame
    d = 0.05
    poses = [(0.0, 0.0, 0.0), (-0.5, 0.0, math.pi / 2), (-0.5, 0.5, 0.0)]
    (parent,) = parents_from_poses(poses, preset("triangle"), d, 1)
    assert parent == pytest.approx((-d, -0.5, 0.0, -1.0), abs=1e-12)


def test_the_command_line_reads_the_policy_names_from_the_registry(creep, capsys):
    from formation_env.apps.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["compare-laws", "--policy", "creep"]).policy == ["creep"]
    with pytest.raises(SystemExit):
        parser.parse_args(["demo", "--help"])
    assert "creep" in capsys.readouterr().out


@pytest.mark.parametrize("name, option", [("zero", "speed"), ("random", "feedforward"), ("creep", "seed_")])
def test_an_option_a_policy_does_not_take_is_a_type_error_naming_the_policy_and_its_options(creep, name, option):
    with pytest.raises(TypeError, match=r"\.for_env takes the options \[.*\], got \['" + option):
        make_policy(name, triangle_env(), **{option: 1})


def test_an_option_of_an_open_ended_for_env_is_checked_by_the_policy():
    with pytest.raises(TypeError, match="NavigationFunctionPolicy"):
        make_policy("nf", triangle_env(), allow_other_formation=True)
    for name in ("learned", str(SHIPPED_POLICY)):  # the registered factory, and a file's path
        expected = r"policy .* takes the options \['allow_other_formation'\], got \['speed'\]"
        with pytest.raises(TypeError, match=expected):
            make_policy(name, triangle_env(), speed=1)


@FUZZ
@given(name=st.sampled_from(list(POLICIES)), formation=st.sampled_from(PRESETS.names()), seed=st.integers(0, 10_000),
       dynamics=st.sampled_from(("kinematic", "pymunk")))
def test_every_registered_policy_on_every_formation_is_a_deterministic_policy_or_refuses_by_name(
    name, formation, seed, dynamics
):
    env = leader_follower_v0.parallel_env(formation=formation, dynamics=dynamics, init="random", max_cycles=6,
                                          neighbours=baselines.policy_neighbours(name))
    try:
        one, two = (make_policy(name, env, seed=seed) for _ in range(2))
    except ValueError as err:  # only the shipped learned policy refuses a formation: it serves the triangle
        assert name.startswith("learned") and formation != "triangle" and repr(formation) in str(err), err
        return
    assert isinstance(one, Policy) and isinstance(inspect.getattr_static(type(one), "for_env"), classmethod)
    obs, infos = env.reset(seed=seed)
    one.reset(seed=seed)
    two.reset(seed=seed)
    while env.agents:
        a, b = one(obs, infos), two(obs, infos)
        assert set(a) == set(env.agents) == set(b)
        for agent in a:  # same seed, same commands, bit for bit; finite and inside the action space
            assert a[agent].tobytes() == b[agent].tobytes()
            assert env.action_space(agent).contains(a[agent]), (agent, a[agent])
        obs, _, _, _, infos = env.step(a)
