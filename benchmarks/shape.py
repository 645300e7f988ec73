"""Shape in the leader's frame: the parents' goals (v0) against the relayed leader frame (v1).

For every preset formation the navigation-function policy drives ``leader_follower_v0``
(``shape="parent"``, the paper's goals) and ``leader_follower_v1`` (``shape="leader"``, slots
in the leader's frame read from the relayed leader frame, ``relay_latency=1``; neighbours off,
they do not change NF's commands):

* **moving leaders** (``circle``, ``random``), random starts (seeds ``0 .. M-1``), 60 s, both
  worlds: mean over the steps after 400 (the last 40 s) and the followers of v0's local error,
  v0's global (leader-frame) error, v1's global error (= its local error by definition), the
  ratios v1 global / v0 local (what one link of the law achieves in the paper's frame; target
  ≤ 1.2) and v0 global / v0 local, and the relay's own error: the distance between the true slot
  ``R(θ_k)ᵀ (g_k − p_k)`` and the block's estimate of it;
* **leader stopped**, random starts (seeds ``0 .. N-1``), 30 s: the final global error of every
  follower, median and maximum over starts and followers, and the share of starts whose every
  follower ends below 1 cm; kinematic world with N starts, pymunk with fewer. Contacts between
  robots that are not parents are not this benchmark's matter: episodes run through them
  (``terminate_on_collision=False``) and the contact episodes are counted.

It also writes ``benchmarks/shape.png``: the final poses of v0 and v1 on ``column`` and
``wedge`` with the leader stopped, from one random start, with the preset's slots.

Run from the repository root::

    python benchmarks/shape.py                    # writes benchmarks/RESULTS.md and shape.png
    python benchmarks/shape.py --stop-seeds 10 --moving-seeds 1 --pymunk-seeds 2 --no-write
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from _common import machine_facts, section_foot, section_head, write_section

from baselines import NavigationFunctionPolicy
from baselines.observations import slot_from_poses
from formation_env import leader_follower_v0, leader_follower_v1
from formation_env.formation import PRESETS
from formation_env.observation import LEADER_FRAME

MOVING_STEPS = 1200  #: 60 s at dt = 0.05 s
SKIP = 400  #: the first 20 s are the transient from the random start
STOP_STEPS = 600  #: 30 s
PLOT = Path(__file__).resolve().parent / "shape.png"
VERSIONS = {"v0": leader_follower_v0, "v1": leader_follower_v1}


def episode(version: str, formation: str, leader: str, dynamics: str, seed: int, steps: int) -> dict:
    """One NF episode: per step and follower the local and global errors (m), with v1 the relay
    error (m), whether a contact happened, and the final poses."""
    env = VERSIONS[version].parallel_env(
        formation=formation, leader=leader, init="random", dynamics=dynamics, max_cycles=steps,
        neighbours=0, terminate_on_collision=False,
    )
    policy = NavigationFunctionPolicy.for_env(env)
    obs, infos = env.reset(seed=seed)
    spec = env.unwrapped.spec
    local, glob, relay, contact = [], [], [], False
    while env.agents:
        obs, _, _, _, infos = env.step(policy(obs))
        local.append([infos[a]["local_error"] for a in env.possible_agents])
        glob.append([infos[a]["global_error"] for a in env.possible_agents])
        contact = contact or any(i["collision"] for i in infos.values())
        if version == "v1":
            poses = env.unwrapped.poses()
            relay.append([
                float(np.hypot(*(np.array(slot_from_poses(poses, spec.formation, spec.robot.d, k))
                                 - obs[a][LEADER_FRAME:LEADER_FRAME + 2])))
                for k, a in enumerate(env.possible_agents, start=1)
            ])
    out = {"local": np.array(local), "global": np.array(glob), "contact": contact, "poses": env.unwrapped.poses(),
           "slots": env.unwrapped.desired_points(), "relay": np.array(relay) if relay else None}
    env.close()
    return out


def moving_cell(formation: str, leader: str, dynamics: str, seeds: int) -> dict:
    v0 = [episode("v0", formation, leader, dynamics, s, MOVING_STEPS) for s in range(seeds)]
    v1 = [episode("v1", formation, leader, dynamics, s, MOVING_STEPS) for s in range(seeds)]

    def mean(runs, key):
        return float(np.mean([r[key][SKIP:].mean() for r in runs]))

    return {
        "v0_local": mean(v0, "local"), "v0_global": mean(v0, "global"), "v1_global": mean(v1, "global"),
        "relay": mean(v1, "relay"), "contacts": sum(r["contact"] for r in v0 + v1),
    }


def stop_cell(formation: str, dynamics: str, seeds: int) -> dict:
    out = {}
    for version in VERSIONS:
        runs = [episode(version, formation, "stop", dynamics, s, STOP_STEPS) for s in range(seeds)]
        finals = np.array([r["global"][-1] for r in runs])  # (seeds, followers)
        out[version] = {
            "median": float(np.median(finals)), "max": float(finals.max()),
            "all_below_1cm": float(np.mean(finals.max(axis=1) < 0.01)), "contacts": sum(r["contact"] for r in runs),
        }
    return out


def plot(seed: int, path: Path) -> None:
    """Final poses of v0 and v1, leader stopped, column and wedge, one random start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(9, 8))
    for row, formation in enumerate(("column", "wedge")):
        for col, version in enumerate(VERSIONS):
            ax = axes[row, col]
            run = episode(version, formation, "stop", "kinematic", seed, STOP_STEPS)
            sx, sy = np.array(run["slots"]).T
            ax.plot(sx, sy, "x", color="tab:red", ms=10, mew=2, label="slot in the leader's frame")
            for i, (x, y, th) in enumerate(run["poses"]):
                ax.add_patch(plt.Circle((x, y), 0.0475, fill=False, color="black" if i == 0 else "tab:blue"))
                ax.arrow(x, y, 0.08 * np.cos(th), 0.08 * np.sin(th), head_width=0.02, color="black")
                if i:
                    p = (x + 0.03 * np.cos(th), y + 0.03 * np.sin(th))
                    ax.plot(*p, ".", color="tab:blue")
                    ax.annotate(str(i), (x, y), textcoords="offset points", xytext=(6, 6))
            worst = run["global"][-1].max()
            ax.set_title(f"{formation}, {version} ({'parent' if version == 'v0' else 'leader'} goals): "
                         f"max global error {1e3 * worst:.1f} mm", fontsize=9)
            ax.set_aspect("equal")
            ax.set_xlim(-1.4, 0.3)
            ax.set_ylim(-1.0, 1.0)
            ax.grid(alpha=0.3)
            if row == 0 and col == 0:
                ax.legend(loc="upper left", fontsize=8)
    fig.suptitle(f"NF, leader stopped at the origin heading +x, random start (seed {seed}), after 30 s", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--stop-seeds", type=int, default=100, help="random starts per preset, leader stopped, kinematic")
    p.add_argument("--pymunk-seeds", type=int, default=10, help="random starts per preset, leader stopped, pymunk")
    p.add_argument("--moving-seeds", type=int, default=3, help="random starts per preset and moving leader")
    p.add_argument("--no-write", action="store_true", help="do not update RESULTS.md and shape.png")
    args = p.parse_args(argv)
    for name in ("stop_seeds", "pymunk_seeds", "moving_seeds"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    started = time.perf_counter()
    moving_rows = []
    for dynamics in ("kinematic", "pymunk"):
        for formation in PRESETS:
            for leader in ("circle", "random"):
                c = moving_cell(formation, leader, dynamics, args.moving_seeds)
                moving_rows.append(
                    f"| {formation} | {leader} | {dynamics} | {1e3 * c['v0_local']:.1f} | {1e3 * c['v0_global']:.1f} "
                    f"| {1e3 * c['v1_global']:.1f} | **{c['v1_global'] / c['v0_local']:.2f}** "
                    f"| {c['v0_global'] / c['v0_local']:.2f} | {1e3 * c['relay']:.1f} | {c['contacts']} |"
                )
                print(moving_rows[-1], flush=True)
    stop_rows = []
    for dynamics, seeds in (("kinematic", args.stop_seeds), ("pymunk", args.pymunk_seeds)):
        for formation in PRESETS:
            c = stop_cell(formation, dynamics, seeds)
            stop_rows.append(
                f"| {formation} | {dynamics} | {seeds} | {1e3 * c['v0']['median']:.2f} | {1e3 * c['v0']['max']:.1f} "
                f"| {1e3 * c['v1']['median']:.2f} | {1e3 * c['v1']['max']:.2f} "
                f"| {100 * c['v0']['all_below_1cm']:.0f} % | **{100 * c['v1']['all_below_1cm']:.0f} %** "
                f"| {c['v0']['contacts']} / {c['v1']['contacts']} |"
            )
            print(stop_rows[-1], flush=True)
    if not args.no_write:
        plot(1, PLOT)
    elapsed = time.perf_counter() - started
    command = "python benchmarks/shape.py"
    if (args.stop_seeds, args.pymunk_seeds, args.moving_seeds) != (100, 10, 3):
        command += (f" --stop-seeds {args.stop_seeds} --pymunk-seeds {args.pymunk_seeds}"
                    f" --moving-seeds {args.moving_seeds}")
    lines = [
        *section_head("shape", "Shape in the leader's frame (`benchmarks/shape.py`)", machine_facts("pymunk", "numpy")),
        "",
        "Systems: the NF policy (defaults, dead-band lift on) with the default 3pi robot on `leader_follower_v0` "
        "(`shape=\"parent\"`: goals from the parents' actual poses, the paper's) and on `leader_follower_v1` "
        "(`shape=\"leader\"`: every follower's goal its slot `c0 + R(θ0) p_des`, read from the relayed leader frame "
        "of its observation, `relay_latency=1` step per hop; `neighbours=0`). Random starts; episodes run through "
        "contacts (counted, not this benchmark's matter).",
        "",
        f"**Moving leader**: 60 s, seeds 0–{args.moving_seeds - 1}, errors in mm, mean over the steps after "
        f"{SKIP} and the followers. v1's local error is its global error by definition. *v1 / v0 local*: v1's "
        "global error against what one link of the law achieves in the paper's frame (target ≤ 1.20); "
        "*v0 global / local*: the accumulation down the hierarchy without the leader frame; *relay*: the distance "
        "between v1's true slot and the block's estimate of it (the latency of one step per hop while the "
        "leader moves; on a steady circle the formation moves rigidly, the leader's pose in every robot's frame "
        "is constant and the one-step-old estimate is exact).",
        "",
        "| formation | leader | world | v0 local | v0 global | v1 global | v1 / v0 local | v0 global / local "
        "| relay error | contact episodes |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
        *moving_rows,
        "",
        "**Leader stopped**: 30 s from random starts; the final global (leader-frame) error of every follower, "
        "median and maximum over starts and followers (mm), the share of starts whose every follower ends below "
        "1 cm, and the episodes with a contact (v0 / v1).",
        "",
        "| formation | world | starts | v0 median | v0 max | v1 median | v1 max | v0 all < 1 cm | v1 all < 1 cm "
        "| contact episodes v0 / v1 |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        *stop_rows,
        "",
        "`benchmarks/shape.png`: final poses of v0 and v1 on `column` and `wedge`, leader stopped, seed 1 "
        "(kinematic): v0 settles on its parents' goals in a turned shape, v1 on the preset's slots.",
        "",
        f"Wall time: {elapsed:.0f} s.",
        "",
        *section_foot("shape", command),
    ]
    text = "\n".join(lines) + "\n"
    if args.no_write:
        print(text)
    else:
        write_section("shape", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
