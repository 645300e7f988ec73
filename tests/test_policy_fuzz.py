"""Every policy on arbitrary observations inside the observation space, not only the env's.

An observation inside the space can still contradict the formation (a mask entry of 0 where
the follower has a parent: the all-zero vector is one), put a parent on top of the follower,
or come for an agent the policy does not serve; privileged infos can lack a follower. Every
policy either answers with a finite action inside the action space for every observed follower,
or raises ``ValueError`` naming the follower, and then acts afterwards exactly as a twin that
never saw the bad input.
"""

from __future__ import annotations

import os
from functools import lru_cache

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from baselines import POLICIES, make_policy, policy_neighbours
from baselines.desai import separation_separation
from formation_env import leader_follower_v0
from formation_env.formation import PRESETS
from formation_env.observation import MASK, OBS_SIZE, REF, SLOT_SIZE

FUZZ = settings(
    max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")), deadline=None, suppress_health_check=[HealthCheck.too_slow]
)

#: every registered policy but the shipped learned one (triangle only, also filtered), tested on its own
LEARNED = ("learned", "learned+filter")
ANALYTIC = tuple(name for name in POLICIES if name not in LEARNED)


@lru_cache(maxsize=None)
def env_for(formation: str, neighbours: int = 0):
    """The env of ``formation``, with the neighbour slots a filtered policy needs."""
    return leader_follower_v0.parallel_env(formation=formation, dynamics="kinematic", init="random",
                                           neighbours=neighbours)


def policy_for(name: str, formation: str):
    policy = make_policy(name, env_for(formation, policy_neighbours(name)), seed=3)
    policy.reset(seed=3)
    return policy


def env_step(formation: str, seed: int, neighbours: int = 0):
    env = env_for(formation, neighbours)
    return env.reset(seed=seed)


@st.composite
def observation_in_space(draw, env, agent: str, n_parents: int) -> np.ndarray:
    """Any float32 vector inside ``agent``'s observation space, with its corners, zeros and
    coincident parents weighted up; mask entries either the formation's or anything in [0, 1]."""
    space = env.observation_space(agent)
    values = []
    for i in range(space.shape[0]):  # the parent slots and the last action, then any neighbour slots
        lo, hi = float(space.low[i]), float(space.high[i])
        values.append(draw(st.one_of(st.just(0.0), st.sampled_from((lo, hi)),
                                     st.floats(lo, hi, width=32, allow_nan=False))))
    obs = np.array(values, dtype=np.float32)
    if draw(st.booleans()):  # the masks the formation implies (then the policy must answer)
        obs[MASK], obs[SLOT_SIZE + MASK] = 1.0, (1.0 if n_parents == 2 else 0.0)
    for base in (0, SLOT_SIZE):
        if draw(st.integers(0, 3)) == 0:  # a parent on top of the follower's output point
            obs[base + REF: base + REF + 2] = 0.0
    for base in range(OBS_SIZE, space.shape[0], 3):
        choice = draw(st.integers(0, 3))
        if choice == 0:  # a neighbour on top of the follower's output point
            obs[base + 1: base + 3] = 0.0
        elif choice == 1:  # a neighbour on a parent's point (the leader, told apart as a parent)
            obs[base + 1: base + 3] = obs[REF: REF + 2]
    if draw(st.integers(0, 5)) == 0:
        obs[:] = 0.0
    assert space.contains(obs)
    return obs


def assert_answer(env, observations, actions) -> None:
    assert set(actions) == set(observations)
    for agent, a in actions.items():
        assert a.dtype == np.float32 and a.shape == (2,) and np.all(np.isfinite(a)), (agent, a)
        assert env.action_space(agent).contains(a), (agent, a)


def check_policy_on(name: str, formation: str, observations, infos, good) -> None:
    """``name`` on ``observations``: an answer inside the action space, or a ``ValueError``
    naming a follower after which it acts as a twin that never saw the input (on ``good``)."""
    env = env_for(formation, policy_neighbours(name))
    policy, twin = policy_for(name, formation), policy_for(name, formation)
    try:
        actions = policy(observations, infos)
    except ValueError as err:
        assert any(str(agent) in str(err) for agent in observations), err
        good_obs, good_infos = good
        after, expected = policy(good_obs, good_infos), twin(good_obs, good_infos)
        assert set(after) == set(expected)
        for agent in expected:
            assert after[agent].tobytes() == expected[agent].tobytes(), agent
    else:
        assert_answer(env, observations, actions)


@FUZZ
@given(data=st.data(), formation=st.sampled_from(PRESETS.names()), name=st.sampled_from(ANALYTIC + LEARNED),
       seed=st.integers(0, 99))
def test_every_policy_answers_or_names_the_follower_on_any_observation_inside_the_space(data, formation, name, seed):
    if name in LEARNED:  # the shipped policy serves the formation it was trained on
        formation = "triangle"
    env = env_for(formation, policy_neighbours(name))
    spec = env.unwrapped.spec
    good = env_step(formation, seed, policy_neighbours(name))
    agents = data.draw(st.lists(st.sampled_from(env.possible_agents), min_size=1, unique=True))
    observations = {
        agent: data.draw(observation_in_space(env, agent, len(spec.formation.parents(k))))
        for k, agent in enumerate(env.possible_agents, start=1) if agent in agents
    }
    infos = good[1]
    if data.draw(st.booleans()):  # infos missing some followers
        infos = {a: i for a, i in infos.items() if data.draw(st.booleans())}
    check_policy_on(name, formation, observations, infos, good)


@FUZZ
@given(data=st.data(), seed=st.integers(0, 99))
def test_the_learned_policy_answers_on_any_observation_inside_the_space(data, seed):
    env = env_for("triangle")
    good = env_step("triangle", seed)
    observations = {
        agent: data.draw(observation_in_space(env, agent, k)) for k, agent in enumerate(env.possible_agents, start=1)
    }
    check_policy_on("learned", "triangle", observations, None, good)


# --- the regressions the fuzz above would have found --------------------------------------------
@pytest.mark.parametrize("name", ["nf", "ll", "ll+ff", "lpsi", "lpsi+ff"])
def test_an_all_zero_observation_is_a_value_error_naming_the_follower(name):
    """All zeros is inside the space (mask low 0) but says 'no parent': was an IndexError."""
    obs, infos = env_step("triangle", 0)
    policy = policy_for(name, "triangle")
    with pytest.raises(ValueError, match=r"follower_2.*mask"):
        policy({**obs, "follower_2": np.zeros(OBS_SIZE, dtype=np.float32)}, infos)


def test_a_two_parent_follower_whose_second_mask_is_zero_is_refused_by_l_l():
    obs, infos = env_step("triangle", 0)
    bad = obs["follower_2"].copy()
    bad[SLOT_SIZE + MASK] = 0.0
    with pytest.raises(ValueError, match=r"follower_2 has 2 parent"):
        policy_for("ll", "triangle")({"follower_2": bad}, infos)


def test_a_second_parent_marked_for_a_one_parent_follower_is_refused():
    obs, infos = env_step("triangle", 0)
    bad = obs["follower_1"].copy()
    bad[SLOT_SIZE + MASK] = 1.0
    with pytest.raises(ValueError, match=r"follower_1 has 1 parent"):
        policy_for("nf", "triangle")({"follower_1": bad})


@pytest.mark.parametrize("which", [0, 1])
def test_l_l_with_a_parent_on_the_follower_gives_zero_not_a_division_by_zero(which):
    parents = [(0.3, 0.2, 1.0, 0.0), (-0.1, 0.4, 1.0, 0.0)]
    parents[which] = (0.0, 0.0, 1.0, 0.0)
    (u, det) = separation_separation(parents[0], parents[1], 0.5, 0.5, 3.0, 0.05)
    assert u == (0.0, 0.0) and det == 0.0
    obs, infos = env_step("triangle", 0)
    bad = obs["follower_2"].copy()
    bad[which * SLOT_SIZE + REF: which * SLOT_SIZE + REF + 2] = 0.0
    for name in ("ll", "ll+ff"):
        actions = policy_for(name, "triangle")({"follower_2": bad}, infos)
        assert actions["follower_2"].tolist() == [0.0, 0.0]


@pytest.mark.parametrize("name", ANALYTIC + ("learned",))
def test_an_unknown_agent_is_a_value_error_naming_it(name):
    obs, infos = env_step("triangle", 0)
    with pytest.raises(ValueError, match="follower_9"):
        policy_for(name, "triangle")({"follower_9": obs["follower_1"]}, infos)


@pytest.mark.parametrize("name", ANALYTIC + ("learned",))
def test_no_observation_gets_no_action(name):
    assert policy_for(name, "triangle")({}, {}) == {}


@pytest.mark.parametrize("name", ANALYTIC + ("learned",))
def test_observations_that_are_not_a_dict_are_a_value_error(name):
    obs, infos = env_step("triangle", 0)
    with pytest.raises(ValueError, match="dict"):
        policy_for(name, "triangle")(list(obs.values()), infos)


@pytest.mark.parametrize("name", ["ll+ff", "lpsi+ff"])
@pytest.mark.parametrize(
    "infos, message",
    [
        ({}, "no entry for follower_1"),
        ({"follower_1": {}}, "no 'parent_velocities'"),
        ({"follower_1": {"parent_velocities": ()}}, "1 \\(v, ω\\) pair"),
        ({"follower_1": {"parent_velocities": ((0.1,),)}}, "must be \\(v m/s, ω rad/s\\)"),
        ({"follower_1": {"parent_velocities": ((float("nan"), 0.0),)}}, "finite"),
        ({"follower_1": {"parent_velocities": (("fast", 0.0),)}}, "must be a number"),
        ("infos", "dict of per-follower infos"),
    ],
)
def test_privileged_feed_forward_with_infos_missing_the_follower_names_it(name, infos, message):
    obs, _ = env_step("triangle", 0)
    with pytest.raises(ValueError, match=message):
        policy_for(name, "triangle")({"follower_1": obs["follower_1"]}, infos)
