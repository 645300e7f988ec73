"""The final error with the leader stopped: where the residual policy must equal the navigation function.

``python -m baselines.rl.stopped --policy residual=PATH --episodes 100`` runs, per preset, that many
episodes from random starts with the leader stopped (pymunk world by default, 60 s, episode ``e``
seeded ``seed + e``), once per policy (``nf`` always), and prints per preset and policy the mean
and largest *final* local error (m: each episode's largest follower error at the last step),
collisions, per policy the largest difference from NF's final error over the episodes (the
residual's target: within 1 mm), the mean local error over the episodes (m: the followers' mean,
averaged over the steps) and its ratio to NF's over the episodes in which neither touched another
robot (the residual's target: at most 1.05). Pose noise and latency are options.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from baselines import make_policy
from formation_env import leader_follower_v0
from formation_env.formation import PRESETS


def final_errors(spec: str, formation: str, episodes: int, seed: int = 20_000, dynamics: str = "pymunk",
                 max_cycles: int = 1200, pose_noise: float = 0.0, heading_noise: float = 0.0,
                 latency: int = 0) -> dict[str, Any]:
    """Final local errors (m) and collisions of policy ``spec`` (a ``make_policy`` name or file)
    on ``episodes`` random starts of ``formation`` with the leader stopped."""
    env = leader_follower_v0.parallel_env(formation=formation, leader="stop", init="random", dynamics=dynamics,
                                          max_cycles=max_cycles, pose_noise=pose_noise,
                                          heading_noise=heading_noise, latency=latency)
    policy = make_policy(spec, env)
    finals, means, contact, collided = [], [], [], 0
    for e in range(episodes):
        total, steps = 0.0, 0
        obs, infos = env.reset(seed=seed + e)
        policy.reset(seed + e)
        hit = False
        while env.agents:
            obs, _, _, _, infos = env.step(policy(obs, infos))
            hit |= any(i["collision"] for i in infos.values())
            total += sum(i["local_error"] for i in infos.values()) / len(infos)
            steps += 1
        finals.append(max(i["local_error"] for i in infos.values()))
        means.append(total / max(steps, 1))
        contact.append(bool(hit))
        collided += hit
    env.close()
    return {"final": finals, "mean": means, "contact": contact, "collisions": collided}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", action="append", default=[], help="LABEL=NAME_OR_PATH (repeatable; nf always runs)")
    p.add_argument("--formation", action="append", default=None, choices=PRESETS.names())
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--dynamics", default="pymunk", choices=("pymunk", "kinematic"))
    p.add_argument("--pose-noise", type=float, default=0.0)
    p.add_argument("--heading-noise", type=float, default=0.0)
    p.add_argument("--latency", type=int, default=0)
    p.add_argument("--json", default=None, help="write the results to this file")
    args = p.parse_args(argv)
    policies = {"nf": "nf"}
    for text in args.policy:
        label, sep, spec = text.partition("=")
        if not sep or not label or not spec:
            p.error(f"--policy {text!r}: give LABEL=NAME_OR_PATH")
        policies[label] = spec
    out: dict[str, Any] = {}
    print("| formation | policy | mean final error (m) | largest (m) | largest |Δ| to NF (m) | collisions "
          "| mean error (m) | mean error / NF's, episodes without contact |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for formation in args.formation or PRESETS.names():
        rows = {label: final_errors(spec, formation, args.episodes, dynamics=args.dynamics,
                                    pose_noise=args.pose_noise, heading_noise=args.heading_noise,
                                    latency=args.latency)
                for label, spec in policies.items()}
        nf = np.array(rows["nf"]["final"])
        clean = ~np.array(rows["nf"]["contact"])
        for label, row in rows.items():
            f, m = np.array(row["final"]), np.array(row["mean"])
            both = clean & ~np.array(row["contact"])
            row["largest_difference_to_nf"] = float(np.max(np.abs(f - nf)))
            ratio = (m[both].mean() / np.array(rows["nf"]["mean"])[both].mean()) if both.any() else float("nan")
            row["mean_ratio_without_contact"] = float(ratio)
            print(f"| {formation} | {label} | {f.mean():.5f} | {f.max():.5f} | {row['largest_difference_to_nf']:.5f} "
                  f"| {row['collisions']}/{len(f)} | {m.mean():.5f} | {ratio:.3f} ({int(both.sum())}) |")
        out[formation] = rows
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"arguments": vars(args), "results": out}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
