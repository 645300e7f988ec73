"""Dead-band compensation of the navigation-function policy (``docs/navigation-function.md`` §11).

With the 3pi's dead band (a wheel commanded below 0.01 m/s does not turn) the uncompensated law
stalls millimetres short of its goal; the ``dead_band="lift"`` option lifts a wanted command below
the band by one factor λ ≥ 1 (direction unchanged) and leaves it alone once the follower is at rest
(within ``rest_within`` of its local goal, until it is beyond ``wake_beyond``).
Here: every preset settles below 1 mm in both worlds from random starts with the leader stopped,
no wheel command changes sign at rest, the lift keeps the command's direction for any command,
and an ideal robot (no dead band) sees bit-identical commands. Metres, seconds, radians.
"""

from __future__ import annotations

import math
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from baselines import NavigationFunctionPolicy
from baselines.navigation import LIFT_FLOOR, goal_distance, lift_dead_band
from baselines.nf_policy import NFOptions
from baselines.observations import observed_parents
from formation_env import RobotParams, leader_follower_v0
from formation_env.formation import PRESETS, preset
from formation_env.geometry import centre_from_output_point
from formation_env.metrics import wheel_sign_changes
from formation_env.robot import wheel_speeds

#: examples per fuzz test: bounded in CI; ``FUZZ_EXAMPLES=2000`` digs deeper
FUZZ = settings(
    max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")), deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
ROBOT = RobotParams()  # the default 3pi: dead band 0.01 m/s, motor lag 0.05 s
SEEDS = range(20)
STEPS = 1200  # 60 s at dt = 0.05 s
TAIL = 400  # the last 20 s: "at rest"
#: presets whose followers have the leader or two robots as parents, so that with the leader
#: stopped the leader-frame (global) error is set by the local errors along the chain; in
#: ``column`` and ``wedge`` a follower whose single parent is a follower holds its offset in that
#: parent's frame, whose heading at rest is whatever the transient left, and only the local error
#: measures the dead band
SHAPE_KEPT = ("triangle", "line", "diamond")


def settle(formation, dynamics: str, seed: int, robot: RobotParams = ROBOT, steps: int = STEPS, **options):
    """Run the NF policy with the leader stopped from a random start; return the final infos and
    the wheel-command sign changes per second over the last ``TAIL`` steps (all followers), or
    ``None`` if the episode ended early (a contact)."""
    env = leader_follower_v0.parallel_env(
        formation=formation, leader="stop", init="random", dynamics=dynamics, robot=robot, max_cycles=steps
    )
    obs, infos = env.reset(seed=seed)
    policy = NavigationFunctionPolicy.for_env(env, **options)
    spec = env.unwrapped.spec
    tail = []  # the commands of the last TAIL steps, (TAIL, followers, 2)
    for t in range(steps):
        actions = policy(obs)
        if t >= steps - TAIL:
            tail.append([actions[agent] for agent in spec.formation.agents])
        obs, _, terminations, _, infos = env.step(actions)
        if any(terminations.values()):
            return None
    env.close()
    return infos, wheel_sign_changes(tail, robot.wheel_base, spec.dt)


def worst(formation, dynamics, seeds=SEEDS, **options):
    """Largest final local and global error (m) and sign changes per second over ``seeds``."""
    runs = [r for r in (settle(formation, dynamics, seed, **options) for seed in seeds) if r is not None]
    assert len(runs) >= len(seeds) // 2, f"{formation}/{dynamics}: most random starts ended in contact"
    local = max(max(i["local_error"] for i in infos.values()) for infos, _ in runs)
    global_ = max(max(i["global_error"] for i in infos.values()) for infos, _ in runs)
    return local, global_, max(rate for _, rate in runs)


# --- the defect, and the fix --------------------------------------------------------------


@pytest.mark.parametrize("dynamics", ["pymunk", "kinematic"])
def test_without_compensation_the_law_stalls_millimetres_short(dynamics):
    """The defect: a wheel commanded below the band does not turn, so the law stops where its
    wheel commands fall below 0.01 m/s, more than 1 mm from the goal."""
    local, _, _ = worst("triangle", dynamics, seeds=range(3), dead_band="none")
    assert local > 2e-3


@pytest.mark.parametrize("dynamics", ["pymunk", "kinematic"])
@pytest.mark.parametrize("formation", PRESETS)
def test_every_preset_settles_below_a_millimetre_without_chattering(formation, dynamics):
    """The default (``dead_band="lift"``), the 3pi, the leader stopped, 20 random starts: every
    follower ends within 1 mm of its goal (leader-frame too, where the preset keeps its shape) and
    no wheel command changes sign in the last 20 s."""
    local, global_, changes_per_second = worst(formation, dynamics)
    assert local < 1e-3
    if formation in SHAPE_KEPT:
        assert global_ < 1e-3
    assert changes_per_second == 0.0


def test_compensation_is_the_default():
    assert NFOptions().dead_band == "lift"


# --- the lift keeps the direction -----------------------------------------------------------

speeds = st.floats(-0.5, 0.5, allow_nan=False)
turns = st.floats(-6.0, 6.0, allow_nan=False)


@FUZZ
@given(
    v=speeds | st.floats(-1e-300, 1e-300), w=turns | st.floats(-1e-300, 1e-300),
    base=st.floats(0.02, 0.3), target=st.floats(1e-4, 0.1),
)
def test_the_lift_scales_by_one_factor_and_clears_the_band(v, w, base, target):
    """For any command: ``(v', ω') = λ (v, ω)`` with λ ≥ 1 (so ``ṗ = J u`` keeps its direction and
    ``V̇`` its sign); a command whose faster wheel was below ``target`` now reaches it; one already
    at or above it, or below ``LIFT_FLOOR`` (subnormal commands once overflowed to inf), is
    returned bit for bit. Everything stays finite."""
    lv, lw, factor = lift_dead_band(v, w, base, target)
    assert math.isfinite(lv) and math.isfinite(lw) and math.isfinite(factor)
    assert factor >= 1.0
    assert lv == factor * v and lw == factor * w
    peak = max(abs(x) for x in wheel_speeds(v, w, base))
    lifted = max(abs(x) for x in wheel_speeds(lv, lw, base))
    if peak < LIFT_FLOOR or peak >= target:
        assert (lv, lw, factor) == (v, w, 1.0)
    else:
        assert lifted == pytest.approx(target, rel=1e-9)


poses = st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi))


@FUZZ
@given(formation=st.sampled_from(PRESETS.names()), data=st.data())
def test_compensated_commands_are_the_laws_lifted_or_left(formation, data):
    """From any poses (a sequence, so the rest state is exercised): each follower's compensated
    command is the uncompensated one times λ ≥ 1, and λ > 1 only where that command's faster wheel
    was below the band, which it then clears."""
    spec = preset(formation)
    lifted = NavigationFunctionPolicy(spec, ROBOT)
    plain = NavigationFunctionPolicy(spec, ROBOT, dead_band="none")
    for _ in range(data.draw(st.integers(1, 4))):
        state = [(0.0, 0.0, 0.0)] + [data.draw(poses) for _ in spec.followers]
        a, b = lifted.act_from_poses(state), plain.act_from_poses(state)
        for agent in spec.agents:
            diag = lifted.diagnostics[agent]
            (lv, lw), (v, w) = a[agent].astype(float), b[agent].astype(float)
            peak = max(abs(x) for x in wheel_speeds(v, w, ROBOT.wheel_base))
            if diag.lift == 1.0:
                assert (lv, lw) == (v, w)
            else:
                assert not diag.resting and diag.mode == "nf"
                assert peak < ROBOT.dead_band * 1.2
                # parallel, to float32 precision of the actions
                assert abs(lv * w - lw * v) <= 1e-6 * (abs(lv) + abs(lw)) * (abs(v) + abs(w))
                assert lv * v >= 0.0 and lw * w >= 0.0  # same sense
                assert max(abs(x) for x in wheel_speeds(lv, lw, ROBOT.wheel_base)) > ROBOT.dead_band


@FUZZ
@given(
    formation=st.sampled_from(PRESETS.names()),
    state=st.lists(poses, min_size=4, max_size=4),
    lag=st.floats(0.0, 0.2),
    options=st.sampled_from([{}, {"dead_band": "none"}, {"lift_margin": 2.0}, {"rest_within": 0.0}]),
)
def test_an_ideal_robot_sees_bit_identical_commands(formation, state, lag, options):
    """No dead band: the option changes nothing, bit for bit (the paper's law is reproduced)."""
    spec = preset(formation)
    robot = RobotParams.ideal(motor_lag=lag)
    state = [(0.0, 0.0, 0.0)] + state[: len(spec.followers)]
    a = NavigationFunctionPolicy(spec, robot, **options).act_from_poses(state)
    b = NavigationFunctionPolicy(spec, robot, dead_band="none").act_from_poses(state)
    assert all(a[k].tobytes() == b[k].tobytes() for k in spec.agents)


# --- rest and waking --------------------------------------------------------------------------


def test_rest_is_entered_within_and_left_beyond_its_thresholds():
    """Hysteresis (§11): approaching its goal, a follower's below-band command is lifted until it is
    within ``rest_within`` of the goal; then it rests (its command is the law's, inside the band)
    until it is beyond ``wake_beyond``."""
    spec = preset("triangle")
    goal = spec.followers[0].desired
    policy = NavigationFunctionPolicy(spec, ROBOT, rest_share=0.0)  # the distance hysteresis alone
    plain = NavigationFunctionPolicy(spec, ROBOT, dead_band="none")
    band = ROBOT.dead_band

    def at(dx):
        """Follower 1's output point ``dx`` (m) behind its goal, heading +x."""
        c = centre_from_output_point(goal[0] - dx, goal[1], 0.0, ROBOT.d)
        state = [(0.0, 0.0, 0.0), (c[0], c[1], 0.0), (c[0], c[1] - 0.5, 0.0)]
        command = policy.act_from_poses(state)["follower_1"].astype(float)
        law = plain.act_from_poses(state)["follower_1"].astype(float)
        peak = max(abs(x) for x in wheel_speeds(*law, ROBOT.wheel_base))
        return command, law, peak, policy.diagnostics["follower_1"]

    command, law, peak, diag = at(0.01)  # far: the law clears 1.2 × band, nothing is lifted
    assert peak > 1.2 * band and diag.lift == 1.0 and not diag.resting and (command == law).all()
    command, law, peak, diag = at(0.002)  # 2 mm: below the band, lifted to exactly 1.2 × band
    assert peak < band and diag.lift > 1.0 and not diag.resting
    assert max(abs(x) for x in wheel_speeds(*command, ROBOT.wheel_base)) == pytest.approx(1.2 * band)
    assert command[0] * law[1] == pytest.approx(command[1] * law[0], rel=1e-5)  # parallel
    command, law, peak, diag = at(0.0006)  # between the thresholds, from beyond: still lifted
    assert diag.lift > 1.0 and not diag.resting
    command, law, peak, diag = at(0.0002)  # within rest_within: at rest, the law's own command
    assert peak < band and diag.resting and diag.lift == 1.0 and (command == law).all()
    command, law, peak, diag = at(0.0006)  # between the thresholds, from within: still at rest
    assert diag.resting and (command == law).all()
    command, law, peak, diag = at(0.0009)  # beyond wake_beyond: lifted again
    assert not diag.resting and diag.lift > 1.0
    policy.reset()  # reset forgets the rest
    assert not policy.controllers["follower_1"].resting
    # within wake_beyond, a law too weak to matter (faster wheel below rest_share × band) rests too
    policy = NavigationFunctionPolicy(spec, ROBOT)
    command, law, peak, diag = at(0.00045)
    assert peak < 0.2 * band and diag.resting and (command == law).all()
    command, law, peak, diag = at(0.0009)  # beyond wake_beyond it is lifted, however weak
    assert diag.lift > 1.0 and not diag.resting


def test_a_reversed_lift_brings_the_follower_to_rest():
    """Within ``wake_beyond``, a lifted command opposite to the previous lifted one means the
    goal was crossed: the follower rests instead of stepping back (which would chatter)."""
    spec = preset("triangle")
    goal = spec.followers[0].desired
    policy = NavigationFunctionPolicy(spec, ROBOT, rest_share=0.0, rest_within=1e-4)

    def at(dx):
        c = centre_from_output_point(goal[0] - dx, goal[1], 0.0, ROBOT.d)
        state = [(0.0, 0.0, 0.0), (c[0], c[1], 0.0), (c[0], c[1] - 0.5, 0.0)]
        return policy.act_from_poses(state)["follower_1"].astype(float), policy.diagnostics["follower_1"]

    forward, diag = at(0.0006)
    assert forward[0] > 0.0 and diag.lift > 1.0
    command, diag = at(-0.0006)  # crossed: the law now says back
    assert diag.resting and diag.lift == 1.0
    assert max(abs(x) for x in wheel_speeds(*command, ROBOT.wheel_base)) < ROBOT.dead_band


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"dead_band": "on"}, "dead_band must be one of"),
        ({"lift_margin": 0.9}, "lift_margin"),
        ({"lift_margin": math.nan}, "lift_margin"),
        ({"rest_within": -0.1}, "rest_within"),
        ({"wake_beyond": math.inf}, "wake_beyond"),
        ({"rest_within": 5e-4, "wake_beyond": 4e-4}, "wake_beyond"),
    ],
)
def test_bad_compensation_options_are_refused(options, message):
    with pytest.raises(ValueError, match=message):
        NavigationFunctionPolicy(preset("triangle"), ROBOT, **options)


# --- the class: any dead band up to the 3pi's, any lag, both worlds ---------------------------


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    formation=st.sampled_from(PRESETS.names()),
    dynamics=st.sampled_from(["pymunk", "kinematic"]),
    band=st.floats(0.001, 0.01),
    lag=st.floats(0.0, 0.1),
    seed=st.integers(0, 2**16),
)
def test_any_dead_band_up_to_the_3pis_settles_below_a_millimetre(formation, dynamics, band, lag, seed):
    """Robots with a dead band up to 0.01 m/s and a motor lag up to 0.1 s, from a random start:
    the local error ends below 1 mm with no sign change at rest (a contact from the random start
    is not this test's business: such a run is skipped)."""
    robot = ROBOT.replace(dead_band=band, motor_lag=lag)
    result = settle(formation, dynamics, seed, robot=robot)
    if result is None:
        return
    infos, changes_per_second = result
    assert max(i["local_error"] for i in infos.values()) < 1e-3
    assert changes_per_second == 0.0


@FUZZ
@given(formation=st.sampled_from(PRESETS.names()), seed=st.integers(0, 2**16), steps=st.integers(0, 30))
def test_the_rest_is_judged_by_the_envs_local_error_seen_from_the_observation(formation, seed, steps):
    """``goal_distance`` of the observed parents is the env's ``local_error`` (to float32 precision
    of the observation): the rest test needs no privileged state."""
    env = leader_follower_v0.parallel_env(formation=formation, leader="circle", init="random", robot=ROBOT)
    obs, infos = env.reset(seed=seed)
    policy = NavigationFunctionPolicy.for_env(env)
    for _ in range(steps):
        obs, _, terminations, _, infos = env.step(policy(obs))
        if any(terminations.values()):
            break
    for agent, controller in policy.controllers.items():
        parents = observed_parents(agent, obs[agent], policy._n_parents[agent])
        assert goal_distance(parents, controller.geometry) == pytest.approx(infos[agent]["local_error"], abs=2e-5)
