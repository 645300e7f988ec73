"""The one recipe type: checked at construction, builds the same env as the keywords it names,
and every application's settings are recipes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env import RobotParams, leader_follower_v0
from formation_env.leaders import LEADERS, Circle, LeaderChoice
from formation_env.recipe import PerEnv, Recipe
from formation_env.starts import INITS, make_start
from formation_env.worlds import WORLDS


def _trajectory(env, steps: int = 20, seed: int = 3) -> list:
    obs, _ = env.reset(seed=seed)
    out = [sorted((k, v.tobytes()) for k, v in obs.items())]
    rng = np.random.default_rng(0)
    for _ in range(steps):
        if not env.agents:
            break
        actions = {a: rng.uniform(env.action_space(a).low, env.action_space(a).high).astype(np.float32)
                   for a in env.agents}
        obs, rewards, *_ = env.step(actions)
        out.append((sorted((k, v.tobytes()) for k, v in obs.items()), sorted(rewards.items()),
                    env.unwrapped.poses()))
    return out


@pytest.mark.parametrize("world", list(WORLDS))
def test_a_recipe_builds_the_env_its_keywords_build_bit_for_bit(world):
    recipe = Recipe(formation="diamond", leader=LeaderChoice("circle", {"v": 0.15, "radius": 0.8}), init="random",
                    world=world, max_cycles=30, pose_noise=0.01, latency=1, terminate_on_collision=False)
    direct = leader_follower_v0.parallel_env(formation="diamond", leader=Circle(v=0.15, radius=0.8), init="random",
                                             dynamics=world, max_cycles=30, pose_noise=0.01, latency=1,
                                             terminate_on_collision=False)
    assert _trajectory(recipe.make_env()) == _trajectory(direct)


def test_a_leader_shape_recipe_builds_v1s_env_bit_for_bit():
    from formation_env import leader_follower_v1

    recipe = Recipe(formation="wedge", init="random", world="kinematic", max_cycles=40, pose_noise=0.005,
                    latency=1, neighbours=3, shape="leader", relay_latency=2, terminate_on_collision=False)
    direct = leader_follower_v1.parallel_env(formation="wedge", init="random", dynamics="kinematic", max_cycles=40,
                                             pose_noise=0.005, latency=1, relay_latency=2,
                                             terminate_on_collision=False)
    built = recipe.make_env()
    assert built.unwrapped.spec.shape == "leader" and built.unwrapped.spec.relay_latency == 2
    assert _trajectory(built) == _trajectory(direct)
    # a parent-shape recipe gives v0's keywords as before: no shape keyword at all
    assert "shape" not in Recipe().env_kwargs() and "relay_latency" not in Recipe().env_kwargs()


def test_the_training_task_builds_its_env_from_a_recipe_as_before():
    from baselines.rl.tasks import DEFAULT_TASK, mixed_leader, mixed_start
    from formation_env.formation import preset

    assert isinstance(DEFAULT_TASK.recipe(), Recipe)
    formation = preset("triangle")
    before = leader_follower_v0.parallel_env(
        formation=formation, leader=mixed_leader(), init=mixed_start(formation), robot=RobotParams(),
        dynamics="kinematic", max_cycles=600, dt=0.05, physics_substeps=5, error_scale=0.1, effort_weight=0.01,
        collision_penalty=300.0,
    )
    assert _trajectory(DEFAULT_TASK.make_env(), steps=30) == _trajectory(before, steps=30)


def test_every_application_setting_is_a_recipe():
    from formation_env.apps import jobs, paper, scenarios
    from formation_env.apps.compare import SUITES

    assert all(isinstance(r, Recipe) for r in SUITES["quick"].cells().values())
    assert list(SUITES["default"].cells()) == [(lead, s) for lead in SUITES["default"].leaders
                                               for s in SUITES["default"].starts]
    assert all(isinstance(s.recipe, Recipe) for s in scenarios.SCENARIOS.values())
    assert all(isinstance(s.recipe("kinematic", 5), Recipe) for s in paper.SCENARIOS)
    job = jobs.Job("nf", "nf", False, "circle_0.1", "random", 0, 10, "kinematic", False)
    assert job.recipe().terminate_on_collision is False
    assert repr(job.recipe().make_env().unwrapped.leader) == repr(Circle(v=0.1, radius=1.0))


def test_stateful_parts_are_fresh_in_every_env_of_one_recipe():
    recipe = Recipe(leader=LeaderChoice("random"), init=PerEnv(lambda formation: (lambda rng, f, r: make_start(
        "formation", rng, f, r)), "formation by hand"))
    a, b = recipe.make_env().unwrapped, recipe.make_env().unwrapped
    assert a.leader is not b.leader
    assert recipe.label == "triangle, leader random, start formation by hand, pymunk"


def test_replace_is_checked_like_a_new_recipe():
    recipe = Recipe()
    assert recipe.replace(world="kinematic").world == "kinematic"
    with pytest.raises(ValueError, match="unknown world 'nowhere'"):
        recipe.replace(world="nowhere")


BAD_FIELDS = {
    "formation": ["hexagon", 3, None],
    "leader": ["warp", 1.0, None],
    "init": ["teleport", 5],
    "world": ["nowhere", None, 1],
    "robot": [{"d": 0.04}, None],
    "max_cycles": [0, -1, 1.5, True, "10"],
    "physics_substeps": [0, 2.0, False],
    "latency": [-1, 0.5, None],
    "dt": [0.0, -0.05, math.nan, math.inf, "0.05", True],
    "arena": [0.0, -1.0, math.nan],
    "pose_noise": [-0.1, math.nan],
    "heading_noise": [-1.0, math.inf],
    "error_scale": [0.0, -0.1],
    "effort_weight": [-0.01, math.nan],
    "collision_penalty": [-1.0, None],
    "walls": [1, "yes", None],
    "terminate_on_collision": [0, "no"],
    "neighbours": [-1, 1.5, None],
    "shape": ["global", None, 1, "Leader"],
    "relay_latency": [-1, 0.5, None],
}


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(sorted(BAD_FIELDS)).flatmap(lambda k: st.tuples(st.just(k), st.sampled_from(BAD_FIELDS[k]))))
def test_a_bad_recipe_field_is_a_value_error_naming_it(case):
    name, value = case
    with pytest.raises(ValueError) as err:
        Recipe(**{name: value})
    message = str(err.value)
    assert name in message or repr(value) in message, message


def test_a_paper_start_on_a_formation_without_one_is_refused_at_construction():
    with pytest.raises(ValueError, match="paper"):
        Recipe(formation="column", init="paper_outside")


# --- leaders and starts by name ---------------------------------------------------------------
def test_an_unknown_start_name_is_a_value_error_not_a_call_of_a_string():
    # make_start("nope") used to fall through to calling the string: TypeError 'str' object is not callable
    with pytest.raises(ValueError, match=r"unknown start 'nope'; choose one of \['formation', 'random'"):
        make_start("nope", np.random.default_rng(0), Recipe().spec(), RobotParams())


@given(st.text(min_size=1, max_size=12).filter(lambda s: s == s.strip()))
def test_any_name_not_registered_is_refused_by_every_registry_with_the_known_names(name):
    for registry in (WORLDS, LEADERS, INITS):
        if name in registry:
            continue
        with pytest.raises(ValueError, match="choose one of"):
            registry[name]


def test_a_leader_choice_checks_its_program_and_its_keywords():
    assert repr(LeaderChoice("circle", {"v": 0.05, "radius": 0.5}).build()) == repr(Circle(0.05, 0.5))
    assert LeaderChoice("stop").label == "stop"
    with pytest.raises(ValueError, match="unknown leader program 'warp'"):
        LeaderChoice("warp")
    with pytest.raises(ValueError, match=r"leader 'circle' does not take \{'speed': 1\}"):
        LeaderChoice("circle", {"speed": 1}).build()
    with pytest.raises(ValueError, match="kwargs must be a mapping"):
        LeaderChoice("circle", [("v", 1)])


def test_arc_and_mixed_leader_live_in_the_library():
    from baselines.rl import tasks
    from formation_env import leaders

    assert LEADERS["arc"] is leaders.Arc
    assert tasks.MixedLeader is leaders.MixedLeader
    assert "mixed" not in LEADERS  # a mixture needs its members: a recipe builds it with PerEnv


# --- the registries themselves --------------------------------------------------------------------
@given(st.lists(st.text(alphabet="abcxyz_0", min_size=1, max_size=6), min_size=1, max_size=6, unique=True))
def test_registering_then_unregistering_leaves_every_registry_as_it_was(names):
    for registry in (WORLDS, LEADERS, INITS):
        before = registry.items()
        fresh = [n for n in names if n not in registry]
        for n in fresh:
            registry.register(n, object())
        assert registry.names() == tuple(name for name, _ in before) + tuple(fresh)  # registration order
        for n in fresh:
            with pytest.raises(ValueError, match="already registered"):
                registry.register(n, object())
            registry.unregister(n)
        assert registry.items() == before


def test_a_recipe_builds_envs_with_neighbours_in_the_observation():
    from formation_env.recipe import Recipe

    plain, with_three = Recipe(world="kinematic"), Recipe(world="kinematic", neighbours=3)
    assert "neighbours" not in plain.env_kwargs()  # v0's layout: the keywords recipes always gave
    obs, _ = with_three.make_env().reset(seed=0)
    assert all(o.shape == (16 + 3 * 3,) for o in obs.values())
    with pytest.raises(ValueError, match="recipe neighbours"):
        Recipe(neighbours=-1)
