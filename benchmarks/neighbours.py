"""Cost of the observation's neighbour block against formation size.

Times ``env.step`` of ``leader_follower_v0`` with ``neighbours=0`` and ``neighbours=3``
(the default of ``leader_follower_v1``) on grid formations of 2, 5, 10, 20 and 50
followers (rows of ``ceil(√n)`` followers 0.3 m apart behind the leader, each following
the robot ahead of it), in both worlds, leader stopped and followers commanded zero so
that nothing collides. Reports µs per step per follower (median over interleaved rounds),
the ratio of that figure at the largest formation to the smallest (target: within 1.5×)
and the time of the neighbour search alone (``FrameKernel._neighbour_rows``) per step.

Run from the repository root::

    python benchmarks/neighbours.py            # full run, writes its section of benchmarks/RESULTS.md
    python benchmarks/neighbours.py --quick    # smoke run, prints only
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time

import numpy as np
from _common import machine_facts, markers, section_head, write_section

from formation_env import FollowerSpec, FormationSpec, leader_follower_v0
from formation_env.frame import true_refs

SIZES = (2, 5, 10, 20, 50)
KS = (0, 3)
WORLDS = ("kinematic", "pymunk")
SPACING = 0.3  # m between neighbouring desired points
TARGET_RATIO = 1.5


def grid_formation(n: int) -> FormationSpec:
    """``n`` followers in rows of ``ceil(√n)`` behind the leader; each follows the robot ahead."""
    width = math.ceil(math.sqrt(n))
    followers = []
    for k in range(n):
        row, col = divmod(k, width)
        parent = 0 if row == 0 else k + 1 - width  # the follower ahead (robot index = follower index + 1)
        followers.append(FollowerSpec((parent,), (-SPACING * (row + 1), SPACING * (col - (width - 1) / 2))))
    return FormationSpec(tuple(followers), name=f"grid{n}")


def make_env(n: int, k: int, world: str):
    env = leader_follower_v0.parallel_env(
        formation=grid_formation(n), leader="stop", dynamics=world, max_cycles=10**9, neighbours=k
    )
    env.reset(seed=0)
    return env


def time_steps(env, steps: int) -> float:
    """Seconds per step over ``steps`` steps of zero commands."""
    actions = {a: np.zeros(2, dtype=np.float32) for a in env.agents}
    step, clock = env.step, time.perf_counter
    t0 = clock()
    for _ in range(steps):
        step(actions)
    assert env.agents, "the benchmark formation ended its episode"
    return (clock() - t0) / steps


def time_search(env, repeats: int) -> float:
    """Seconds per call of the neighbour search on the env's current poses."""
    kernel, w = env._kernel, env._world
    refs = true_refs(w.x, w.y, w.theta, env.spec.robot.d)
    clock = time.perf_counter
    t0 = clock()
    for _ in range(repeats):
        kernel._neighbour_rows(*refs)
    return (clock() - t0) / repeats


def measure(steps: int, rounds: int) -> dict:
    envs = {(w, n, k): make_env(n, k, w) for w in WORLDS for n in SIZES for k in KS}
    for env in envs.values():
        time_steps(env, max(1, steps // 5))  # warm-up
    samples: dict = {key: [] for key in envs}
    keys = list(envs)
    for r in range(rounds):  # interleaved, the order rotating, against a noisy machine
        for key in keys[r % len(keys):] + keys[: r % len(keys)]:
            samples[key].append(time_steps(envs[key], steps))
    per_step = {key: statistics.median(v) for key, v in samples.items()}
    search = {n: time_search(envs[("kinematic", n, 3)], 50 * rounds) for n in SIZES}
    return {"per_step": per_step, "search": search}


def report(result: dict) -> list[str]:
    per_step, search = result["per_step"], result["search"]
    lines = [
        "| world | K | " + " | ".join(f"{n} followers" for n in SIZES) + f" | ratio {SIZES[-1]}/{SIZES[0]} |",
        "|---|---|" + "---|" * (len(SIZES) + 1),
    ]
    for w in WORLDS:
        for k in KS:
            per = [1e6 * per_step[(w, n, k)] / n for n in SIZES]
            lines.append(f"| {w} | {k} | " + " | ".join(f"{p:.1f}" for p in per) + f" | {ratio(per_step, w, k):.2f} |")
    lines += [
        "",
        "µs per step per follower (median over interleaved rounds). Neighbour search alone "
        "(`FrameKernel._neighbour_rows`, K = 3), µs per step: "
        + ", ".join(f"{n} followers {1e6 * search[n]:.1f}" for n in SIZES)
        + "; its share of a kinematic step at K = 3: "
        + ", ".join(f"{100 * search[n] / per_step[('kinematic', n, 3)]:.0f} % at {n}" for n in SIZES)
        + ".",
        "",
        f"Target: the ratio (µs per follower at {SIZES[-1]} over {SIZES[0]} followers) at most {TARGET_RATIO}: "
        + ", ".join(
            f"{w} K={k} {'met' if ratio(per_step, w, k) <= TARGET_RATIO else 'NOT met'}" for w in WORLDS for k in KS
        )
        + ". The cost per follower falls with size because a step's fixed cost (leader, drive model, "
        "dicts) is shared; the neighbour search is a stable sort on Python floats below 8 robots and one "
        "numpy pass (an (n − 1) × n separation matrix and a stable argsort per row) from 8 on, so it adds "
        "no Python loop over pairs.",
    ]
    return lines


def ratio(per_step: dict, world: str, k: int) -> float:
    """µs per follower at the largest formation over the smallest."""
    return (per_step[(world, SIZES[-1], k)] / SIZES[-1]) / (per_step[(world, SIZES[0], k)] / SIZES[0])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smoke run; prints, writes nothing")
    parser.add_argument("--steps", type=int, default=200, help="steps per timed block")
    parser.add_argument("--rounds", type=int, default=7, help="interleaved rounds")
    args = parser.parse_args(argv)
    steps, rounds = (10, 2) if args.quick else (args.steps, args.rounds)
    lines = report(measure(steps, rounds))
    print("\n".join(lines))
    if not args.quick:
        section = section_head("neighbours", "Neighbours in the observation: cost against formation size",
                               machine_facts("numpy", "pymunk"))
        section += ["", f"Command: `python benchmarks/neighbours.py --steps {steps} --rounds {rounds}`", "", *lines]
        section += ["", markers("neighbours")[1], ""]
        write_section("neighbours", "\n".join(section))
    return 0


if __name__ == "__main__":
    sys.exit(main())
