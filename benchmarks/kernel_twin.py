"""What the fast kernel buys: the readable reference against ``FrameKernel``, per step.

One *step* here is everything a PettingZoo step returns from a set of poses:
observations, errors, rewards, infos and the contact/outside flags.

* **kernel** — one call of :class:`formation_env.frame.FrameKernel` (Python floats,
  the env's hot path), on a state of ``n`` robots;
* **reference** — the readable numpy functions it is the twin of
  (:func:`formation_env.observation.observe`, :func:`~formation_env.observation.parent_velocities`,
  :func:`formation_env.reward.reward`, ``local_error``, ``global_error``,
  ``chart_error``, ``nearest_distances``, ``in_contact``, ``outside``), on the same single state,
  sharing one :func:`formation_env.geometry.frame_geometry` as the vector env does;
* **reference ×B** — the same functions called once on ``B`` (default 1024) states
  stacked along a leading batch axis, reported per state (what a batched vector env
  built on them pays per formation).

Formations of 3, 5, 10 and 50 robots (``chain(n)``: every second follower has two
parents). States are random poses, commands and velocities, built once; the kernel
is fed them as Python lists, as the env does. The machine may be noisy, so all
systems are timed in one run, interleaved: after a warm-up, each round times one
block of calls of every system (the order rotates every round); the reported time
is the median over rounds.

Run from the repository root::

    python benchmarks/kernel_twin.py            # full run, writes benchmarks/RESULTS.md
    python benchmarks/kernel_twin.py --quick    # smoke run, prints only

The results go into this script's section of ``benchmarks/RESULTS.md``
(between the ``kernel_twin`` markers); other sections are kept.
"""

from __future__ import annotations

import argparse
import gc
import os
import shlex
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
from _common import RESULTS, machine_facts, section_foot, section_head, write_section

from formation_env import FollowerSpec, FormationSpec, RobotParams
from formation_env.frame import FrameKernel, true_refs
from formation_env.geometry import frame_geometry
from formation_env.observation import ObservationModel, observe, parent_velocities
from formation_env.reward import (
    RewardWeights,
    chart_error,
    global_error,
    in_contact,
    local_error,
    nearest_distances,
    outside,
    reward,
)

NAME = "kernel_twin"
SIZES = (3, 5, 10, 50)
ROBOT = RobotParams()
WEIGHTS = RewardWeights()
DT, ARENA, BOUND = 0.05, 30.0, 100.0


def chain(n: int) -> FormationSpec:
    """``n`` robots on a grid of 0.5 m behind the leader; follower ``k`` follows ``k − 1``,
    and every even one also ``k − 2`` (two parents)."""
    followers = []
    for k in range(1, n):
        row, col = divmod(k, 5)
        parents = (k - 1,) if k % 2 or k < 2 else (k - 2, k - 1)
        followers.append(FollowerSpec(parents, (-0.5 * (row + 1), 0.5 * (col - 2))))
    return FormationSpec(tuple(followers), name=f"chain{n}")


def states(n: int, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``count`` random states of ``n`` robots: poses ``(X, Y, θ)``, commands and body velocities."""
    rng = np.random.default_rng(seed)
    poses = np.concatenate((rng.uniform(-5, 5, (count, n, 2)), rng.uniform(-4, 4, (count, n, 1))), -1)
    return poses, rng.uniform(-0.5, 0.5, (count, n, 2)), rng.uniform(-0.5, 0.5, (count, n, 2))


def reference_step(spec: FormationSpec, poses: np.ndarray, action: np.ndarray, body: np.ndarray) -> tuple:
    """Everything a step returns, from the reference functions (any leading batch dims)."""
    d = ROBOT.d
    g = frame_geometry(poses, d)  # the frame's shared geometry, once (as the vector env does)
    errors, nearest = local_error(spec, g, d), nearest_distances(g)
    return (
        observe(spec, g, action, d, BOUND),
        reward(spec, g, action, ROBOT, WEIGHTS, DT, errors=errors, nearest=nearest),
        errors,
        global_error(spec, g, d),
        chart_error(spec, g, d),
        nearest,
        parent_velocities(spec, body),
        in_contact(g, ROBOT),
        outside(g, ARENA),
    )


class System:
    """A thing to time: ``call()`` does ``per_call`` steps."""

    def __init__(self, name: str, call: Callable[[], object], per_call: int = 1) -> None:
        self.name, self.call, self.per_call = name, call, per_call
        self.samples: list[float] = []  # seconds per step, one per timed block

    def block(self, calls: int) -> float:
        call, clock = self.call, time.perf_counter
        t0 = clock()
        for _ in range(calls):
            call()
        return (clock() - t0) / (calls * self.per_call)


def systems_for(n: int, batch: int) -> tuple[System, System, System]:
    spec = chain(n)
    kernel = FrameKernel(spec, ROBOT, WEIGHTS, DT, ObservationModel(spec, ROBOT, BOUND), ARENA)
    poses, action, body = states(n, max(batch, 64))
    singles = []
    for b in range(64):  # kernel inputs as the env holds them: Python lists
        x, y, th = (poses[b, :, i].tolist() for i in range(3))
        v, w = action[b, :, 0].tolist(), action[b, :, 1].tolist()
        singles.append((x, y, th, v, w, [False] * n, body[b, :, 0].tolist(), body[b, :, 1].tolist(),
                        (0.1, 0.0), 1.0, true_refs(x, y, th, ROBOT.d)))
    cursor = {"k": 0, "r": 0}

    def kernel_call() -> None:
        i = cursor["k"] = (cursor["k"] + 1) % 64
        kernel(*singles[i])

    def reference_call() -> None:
        i = cursor["r"] = (cursor["r"] + 1) % 64
        reference_step(spec, poses[i], action[i], body[i])

    stacked = (poses[:batch], action[:batch], body[:batch])
    return (
        System(f"kernel, {n} robots", kernel_call),
        System(f"reference, {n} robots", reference_call),
        System(f"reference ×{batch}, {n} robots (per formation)", lambda: reference_step(spec, *stacked), batch),
    )


def measure(systems: list[System], rounds: int, seconds: float, warmup: int) -> None:
    """Interleaved rounds; each block lasts about ``seconds`` per system."""
    calls = {}
    for s in systems:
        for _ in range(warmup):
            s.call()
        t0 = time.perf_counter()
        s.call()
        calls[s.name] = max(1, int(seconds / max(time.perf_counter() - t0, 1e-7)))
    gc.collect()
    gc.disable()
    try:
        for r in range(rounds):
            shift = r % len(systems)
            for s in systems[shift:] + systems[:shift]:
                s.samples.append(s.block(calls[s.name]))
    finally:
        gc.enable()


def med_us(s: System) -> float:
    return 1e6 * statistics.median(s.samples)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--rounds", type=int, default=None, help="timed rounds per system (default 15; quick: 3)")
    p.add_argument("--block", type=float, default=None, help="seconds per timed block (default 0.1; quick: 0.02)")
    p.add_argument("--batch", type=int, default=1024, help="formations per batched reference call (default 1024)")
    p.add_argument("--quick", action="store_true", help="smoke run: few short rounds, does not write RESULTS.md")
    p.add_argument("--no-write", action="store_true", help=f"do not update {RESULTS.name}")
    args = p.parse_args(argv)
    rounds = args.rounds if args.rounds is not None else (3 if args.quick else 15)
    block = args.block if args.block is not None else (0.02 if args.quick else 0.1)
    if rounds < 1 or not block > 0 or args.batch < 1:
        p.error("--rounds and --batch must be ≥ 1, --block > 0")

    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    t0 = time.perf_counter()
    table = {n: systems_for(n, args.batch) for n in SIZES}
    measure([s for trio in table.values() for s in trio], rounds, block, warmup=3)
    elapsed = time.perf_counter() - t0

    rows = []
    for n, (kernel, ref, batched) in table.items():
        k, r, b = med_us(kernel), med_us(ref), med_us(batched)
        rows.append((n, k, r, b, r / k, b / k))
    head = f"{'robots':>6}  {'kernel µs':>10}  {'reference µs':>12}  {f'ref ×{args.batch} µs/formation':>24}  " \
           f"{'ref / kernel':>12}  {'ref batched / kernel':>20}"
    out = [head] + [
        f"{n:>6}  {k:>10.1f}  {r:>12.1f}  {b:>24.2f}  {rk:>11.2f}×  {bk:>19.3f}×" for n, k, r, b, rk, bk in rows
    ]
    method = (f"median over {rounds} interleaved rounds of ~{block:g} s blocks per system, gc off while timing; "
              f"wall time {elapsed:.1f} s; load average before: {load}")
    out += ["", method]
    print("\n".join(out))

    command = " ".join(["python benchmarks/kernel_twin.py", *map(shlex.quote, argv)])
    md = section_head(NAME, "Kernel and reference (`benchmarks/kernel_twin.py`)", machine_facts("numpy"))
    md += [
        "",
        "Time per step (observations, errors, rewards, infos, flags) of `FrameKernel` against the readable "
        "reference functions of `formation_env/observation.py` and `formation_env/reward.py` on one state, "
        f"and the reference called once on {args.batch} stacked states (per state). Formations `chain(n)`; "
        "random states.",
        "",
        f"Method: {method}.",
        "",
        f"| robots | kernel µs | reference µs | reference ×{args.batch} µs per formation | reference / kernel "
        "| batched reference / kernel |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    md += [f"| {n} | {k:.1f} | {r:.1f} | {b:.2f} | {rk:.2f}× | {bk:.3f}× |" for n, k, r, b, rk, bk in rows]
    md += ["", *section_foot(NAME, command)]
    if not (args.quick or args.no_write):
        write_section(NAME, "\n".join(md) + "\n")
        print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
