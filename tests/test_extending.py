"""README "Extending": a world, a leader program, a preset are a module plus one registry line,
after which the env, recipes and every command line accept the name (and forget it again)."""

from __future__ import annotations

import argparse
from collections.abc import Iterator

import pytest

from formation_env import FollowerSpec, leader_follower_v0, preset
from formation_env.apps.cli import build_parser
from formation_env.formation import PRESETS
from formation_env.leaders import LEADERS, LeaderProgram
from formation_env.recipe import Recipe
from formation_env.starts import INITS
from formation_env.worlds import WORLDS, KinematicWorld


class Frozen(KinematicWorld):
    """Exact arcs for the leader; the followers never move."""

    def step(self, v, omega):
        super().step([v[0]] + [0.0] * (self.n - 1), [omega[0]] + [0.0] * (self.n - 1))


class Zigzag(LeaderProgram):
    name = "zigzag"

    def __init__(self, v=0.1, omega=0.3, period=4.0):
        self.v, self.omega, self.period = v, omega, period
        self.v_bound, self.omega_bound = v, omega

    def __call__(self, t, pose):
        return self.v, (self.omega if int(t // self.period) % 2 == 0 else -self.omega)


def _echelon(side):
    return FollowerSpec((0,), (-side, -side)), FollowerSpec((1,), (-side, -2 * side))


@pytest.fixture
def frozen():
    WORLDS.register("frozen", lambda n, *, dt, **_: Frozen(n, dt), summary="followers stand still")
    yield "frozen"
    WORLDS.unregister("frozen")


@pytest.fixture
def zigzag():
    LEADERS.register("zigzag", Zigzag, summary="zigzag")
    yield "zigzag"
    LEADERS.unregister("zigzag")


@pytest.fixture
def echelon():
    PRESETS.register("echelon", _echelon, summary="a diagonal")
    yield "echelon"
    PRESETS.unregister("echelon")


def _choices(parser: argparse.ArgumentParser, dest: str) -> Iterator[tuple[str, set[str]]]:
    """``(command path, choices)`` of every option ``dest`` in ``parser`` and its subcommands."""
    stack = [("formation-env", parser)]
    while stack:
        path, p = stack.pop()
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                stack.extend((f"{path} {name}", sub) for name, sub in action.choices.items())
            elif action.dest == dest and action.choices is not None:
                yield path, set(action.choices)


def _zero(env):
    return {a: env.action_space(a).low * 0.0 for a in env.agents}


# --- a world -----------------------------------------------------------------------------------
def test_a_registered_world_runs_in_the_env_and_its_followers_stay_put(frozen):
    env = leader_follower_v0.parallel_env(dynamics=frozen, leader="straight", max_cycles=5)
    env.reset(seed=0)
    before = env.unwrapped.poses()
    for _ in range(3):
        env.step({a: env.action_space(a).high for a in env.agents})
    after = env.unwrapped.poses()
    assert after[1:] == before[1:]  # full speed asked, the frozen world keeps them
    # the leader drives on at up to 0.1 m/s (the motors' lag takes some of the first 0.15 s)
    assert before[0][0] + 0.005 < after[0][0] <= before[0][0] + 3 * 0.05 * 0.1 + 1e-12
    assert Recipe(world=frozen, leader="straight").make_env().unwrapped.spec.dynamics == frozen


def test_a_registered_world_is_a_choice_of_every_dynamics_option_and_goes_away_unregistered(frozen):
    found = list(_choices(build_parser(), "dynamics"))
    commands = {path for path, _ in found}
    assert {"formation-env demo", "formation-env compare", "formation-env train", "formation-env reproduce-paper",
            "formation-env compare-laws"} <= commands
    for path, choices in found:
        assert choices - {"both"} == set(WORLDS), path
        assert frozen in choices, path
    args = build_parser().parse_args(["demo", "--dynamics", frozen])
    assert args.dynamics == frozen
    WORLDS.unregister(frozen)
    try:
        with pytest.raises(ValueError, match="dynamics must be one of"):
            leader_follower_v0.parallel_env(dynamics=frozen)
        with pytest.raises(SystemExit):
            build_parser().parse_args(["demo", "--dynamics", frozen])
    finally:
        WORLDS.register(frozen, lambda n, *, dt, **_: Frozen(n, dt))


def test_a_world_name_is_registered_once():
    with pytest.raises(ValueError, match="world 'pymunk' is already registered"):
        WORLDS.register("pymunk", lambda n, **_: None)


def test_the_real_robots_serve_their_own_dynamics_beside_every_registered_world(frozen):
    from formation_env.hardware.env import RealFormationEnv

    assert RealFormationEnv.dynamics_choices() == (*WORLDS, "real")
    assert frozen in RealFormationEnv.dynamics_choices()


# --- a leader program ---------------------------------------------------------------------------
def test_a_registered_leader_program_drives_the_leader(zigzag):
    env = leader_follower_v0.parallel_env(leader=zigzag, dynamics="kinematic", max_cycles=200)
    env.reset(seed=0)
    thetas = []
    for _ in range(160):  # 8 s: four seconds left, four right
        env.step(_zero(env))
        thetas.append(env.unwrapped.poses()[0][2])
    assert isinstance(env.unwrapped.leader, Zigzag)
    assert thetas[79] == pytest.approx(0.3 * 4.0, abs=0.02)  # turned left for 4 s at 0.3 rad/s
    assert thetas[159] == pytest.approx(0.0, abs=0.03)  # and back


def test_a_registered_leader_program_is_a_choice_of_every_leader_option(zigzag):
    found = list(_choices(build_parser(), "leader"))
    assert {path for path, _ in found} >= {"formation-env demo", "formation-env train"}
    for path, choices in found:
        assert zigzag in choices, path
        assert set(LEADERS) - {"external"} <= choices, path


# --- a preset -----------------------------------------------------------------------------------
def test_a_registered_preset_builds_and_runs(echelon):
    spec = preset(echelon, side=0.4)
    assert spec.name == echelon
    assert [f.desired for f in spec.followers] == [(-0.4, -0.4), (-0.4, -0.8)]
    env = leader_follower_v0.parallel_env(formation=echelon, max_cycles=3)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"follower_1", "follower_2"}
    assert Recipe(formation=echelon).spec() == preset(echelon)


def test_a_registered_preset_is_a_choice_of_every_formation_option(echelon):
    found = list(_choices(build_parser(), "formation"))
    assert {path for path, _ in found} >= {"formation-env demo", "formation-env train"}
    for path, choices in found:
        extra = {"general"} if path == "formation-env train" else set()  # train: every formation at once
        assert choices == set(PRESETS) | extra, path


def test_every_init_option_offers_the_registered_starts():
    found = list(_choices(build_parser(), "init"))
    assert found
    for path, choices in found:
        assert choices - {"mixed"} == set(INITS), path


def test_an_unknown_preset_is_a_value_error_listing_the_registered_ones(echelon):
    with pytest.raises(ValueError, match=r"unknown formation 'nope'.*'echelon'"):
        preset("nope")
