"""Dead-band compensation of the navigation-function policy: final errors and chattering.

For every preset formation and both worlds (pymunk, kinematic), the NF policy with
``dead_band="lift"`` (the default) and ``dead_band="none"`` runs episodes with the default 3pi
robot (dead band 0.01 m/s, motor lag 0.05 s), the leader stopped and random starts (seeds
``0 .. N-1``), for 60 s. Per cell it reports the final local and leader-frame (global) errors of
every follower (median and maximum over seeds and followers, mm), the share of followers below
1 mm, the wheel-command sign changes per second over the last 20 s (at rest; maximum over runs
of the sum over followers) and the episodes that ended in a contact (skipped from the figures).
Then the ``compare`` suite (``default``, in one process) for ``nf`` with and without the
compensation: the mean and steady local and global errors per leader program.

Run from the repository root::

    python benchmarks/deadband.py                 # 100 seeds, writes benchmarks/RESULTS.md
    python benchmarks/deadband.py --seeds 5 --no-write

The results go into this script's section of ``benchmarks/RESULTS.md`` (between the
``deadband`` markers); other sections are kept.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import tempfile
import time

import numpy as np
from _common import machine_facts, section_foot, section_head, write_section

from baselines import POLICIES, NavigationFunctionPolicy
from baselines.policy import factory
from formation_env import RobotParams, leader_follower_v0
from formation_env.apps import compare
from formation_env.formation import PRESETS
from formation_env.metrics import wheel_sign_changes

STEPS = 1200  #: 60 s at dt = 0.05 s
TAIL = 400  #: the last 20 s, "at rest"
WORLDS = ("pymunk", "kinematic")


def episode(formation: str, dynamics: str, seed: int, compensation: str):
    """Final local and global errors (m) of every follower and wheel-command sign changes per
    second over the last ``TAIL`` steps, or ``None`` after a contact."""
    robot = RobotParams()
    env = leader_follower_v0.parallel_env(
        formation=formation, leader="stop", init="random", dynamics=dynamics, robot=robot, max_cycles=STEPS
    )
    obs, infos = env.reset(seed=seed)
    policy = NavigationFunctionPolicy.for_env(env, dead_band=compensation)
    spec = env.unwrapped.spec
    tail = []  # the commands of the last TAIL steps, (TAIL, followers, 2)
    for t in range(STEPS):
        actions = policy(obs)
        if t >= STEPS - TAIL:
            tail.append([actions[agent] for agent in spec.formation.agents])
        obs, _, terminations, _, infos = env.step(actions)
        if any(terminations.values()):
            env.close()
            return None
    env.close()
    local = [i["local_error"] for i in infos.values()]
    global_ = [i["global_error"] for i in infos.values()]
    return local, global_, wheel_sign_changes(tail, robot.wheel_base, spec.dt)


def cell(formation: str, dynamics: str, compensation: str, seeds: int) -> dict:
    runs = [r for r in (episode(formation, dynamics, s, compensation) for s in range(seeds)) if r is not None]
    local = np.array([x for r in runs for x in r[0]]) * 1e3
    global_ = np.array([x for r in runs for x in r[1]]) * 1e3
    return {
        "runs": len(runs),
        "contacts": seeds - len(runs),
        "local_median": float(np.median(local)),
        "local_max": float(local.max()),
        "local_below": float(np.mean(local < 1.0)),
        "global_median": float(np.median(global_)),
        "global_max": float(global_.max()),
        "changes": max(r[2] for r in runs),
    }


#: the NF policy without compensation, registered for this script's comparison only
UNLIFTED = "nf (dead_band=none)"


def compare_rows(suite: str) -> list[str]:
    """Rows of the ``compare`` suite's per-leader table for ``nf`` with and without the lift."""
    if UNLIFTED not in POLICIES:
        POLICIES.register(UNLIFTED, factory(NavigationFunctionPolicy, dead_band="none"), summary="NF, no lift")
    with tempfile.TemporaryDirectory() as out:
        report = compare.run_compare(
            policies=["nf", UNLIFTED], suite=suite, workers=1, progress=False, plots=False, out_dir=out
        )
    rows = []
    keys = ("mean_error_mean", "steady_error_mean", "global_mean_error_mean", "global_steady_error_mean")
    for row in report.by_policy_leader:
        values = " | ".join(f"{1e3 * row[k]:.2f}" for k in keys)
        rows.append(f"| {row['leader']} | `{row['policy']}` | {row['n_episodes']} | {row['n_collided']} | {values} |")
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=100, help="random starts per preset, world and option (default 100)")
    p.add_argument("--formations", default=",".join(PRESETS), help="comma-separated presets (default: all)")
    p.add_argument("--suite", default="default", choices=list(compare.SUITES), help="compare suite (default: default)")
    p.add_argument("--no-write", action="store_true", help="do not update RESULTS.md")
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error(f"--seeds must be at least 1, got {args.seeds}")
    formations = [f.strip() for f in args.formations.split(",") if f.strip()]
    unknown = sorted(set(formations) - set(PRESETS))
    if unknown:
        p.error(f"--formations: unknown {unknown}; presets are {list(PRESETS)}")
    started = time.perf_counter()
    rows = []
    for formation in formations:
        for dynamics in WORLDS:
            for compensation in ("lift", "none"):
                c = cell(formation, dynamics, compensation, args.seeds)
                rows.append(
                    f"| {formation} | {dynamics} | `{compensation}` | {c['runs']} | {c['contacts']} | "
                    f"{c['local_median']:.3f} | {c['local_max']:.3f} | {100 * c['local_below']:.0f} % | "
                    f"{c['global_median']:.3f} | {c['global_max']:.3f} | {c['changes']:.2f} |"
                )
                print(rows[-1], flush=True)
    suite_rows = compare_rows(args.suite)
    print("\n".join(suite_rows), flush=True)
    elapsed = time.perf_counter() - started
    command = "python benchmarks/deadband.py" + ("" if args.seeds == 100 else f" --seeds {args.seeds}")
    if args.suite != "default":
        command += f" --suite {args.suite}"
    if args.formations != ",".join(PRESETS):
        command += f" --formations {shlex.quote(args.formations)}"
    lines = [
        *section_head(
            "deadband", "Dead-band compensation (`benchmarks/deadband.py`)", machine_facts("pymunk", "numpy")
        ),
        "",
        f"Systems: the NF policy on every preset, `leader=\"stop\"`, `init=\"random\"` (seeds 0–{args.seeds - 1}), "
        "the default 3pi robot (dead band 0.01 m/s, motor lag 0.05 s), 60 s episodes, both worlds; "
        "`dead_band=\"lift\"` (the default, `docs/navigation-function.md` §11) against `\"none\"`.",
        "",
        "Columns: episodes measured and episodes that ended in a contact from the random start (not "
        "counted); final local and leader-frame (global) error of every follower, median and maximum "
        "(mm), share of followers whose local error is below 1 mm; wheel-command sign changes per "
        "second over the last 20 s (the largest over the episodes, all followers together). In "
        "`column` and `wedge` a follower whose single parent is a follower holds its offset in that "
        "parent's frame, so their global error measures the parents' headings, not the dead band.",
        "",
        "| formation | world | `dead_band` | episodes | contacts | local median mm | local max mm "
        "| local < 1 mm | global median mm | global max mm | sign changes /s at rest |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
        f"The `compare` suite `{args.suite}` (3pi robots, pymunk), `nf` with the lift (the default) and "
        f"without: errors in mm, means over the suite's episodes per leader program.",
        "",
        "| leader | policy | episodes | collided | mean error | steady error | mean global error "
        "| steady global error |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
        *suite_rows,
        "",
        f"Wall time: {elapsed:.0f} s.",
        "",
        *section_foot("deadband", command),
    ]
    text = "\n".join(lines) + "\n"
    if args.no_write:
        print(text)
    else:
        write_section("deadband", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
