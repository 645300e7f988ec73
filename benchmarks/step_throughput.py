"""Step throughput of ``leader_follower_v0`` against a bare pymunk loop and MPE2.

Measures ``env.step`` per second of the parallel env (triangle formation, circle
leader, 3 robots) with ``dynamics="pymunk"`` and ``dynamics="kinematic"``, and
compares it with

* a bare pymunk loop doing the physics work of the env's world
  (:class:`formation_env.worlds.PymunkWorld`) and nothing else: same bodies,
  shapes, constraints, space settings, per-substep control update and pose
  read-out, written against raw pymunk;
* MPE2's cooperative-navigation env ``simple_spread`` (N=3, discrete actions), if
  ``mpe2`` is installed: ``simple_spread_v4`` (mpe2 ≥ 1.2) or ``simple_spread_v3``
  (earlier), whichever the installed mpe2 has; the output names the one it ran.

Actions are built once, so action sampling is not measured. The machine this
runs on may be noisy, so all systems are timed in one run, interleaved: after a
warm-up, each round times one block of ``--steps`` steps of every system (the
order rotates every round), and the reported time per step of a system is the
median over rounds. Episode resets happen outside the timed spans.

Run from the repository root::

    python benchmarks/step_throughput.py            # full run, writes benchmarks/RESULTS.md
    python benchmarks/step_throughput.py --quick    # smoke run, prints only

The results go into this script's section of ``benchmarks/RESULTS.md``
(between the ``step_throughput`` markers); other sections are kept.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import math
import shlex
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
import pymunk
from _common import RESULTS, machine_facts, section_foot, section_head, version, write_section

from formation_env import leader_follower_v0

DT = 0.05  # control period of the env (s)
FOLLOWER_ACTION = (0.05, 0.1)  # (v m/s, ω rad/s): slow, never collides or leaves the arena

# robot and world constants of the env's defaults (RobotParams / worlds.physics)
RADIUS = 0.0475
MASS = 0.13
TRACTION_FORCE = 0.8
TRACTION_TORQUE = 0.032  # traction_force · wheel_base / 2
COLLISION_SLOP = 2e-4
CONTACT_CORRECTION = 0.4
SOLVER_ITERATIONS = 10

TARGET_PHYSICS_OVERHEAD = 3.0  # env(pymunk) time per step ≤ 3 × bare pymunk
TARGET_MPE_SPEEDUP = 10.0  # env(pymunk) steps/s ≥ 10 × MPE2


# --- the systems ------------------------------------------------------------------------


class System:
    """A thing to time: ``run(n)`` takes up to ``n`` steps and returns how many it took
    (fewer if the episode ended); ``ended()`` tells whether the episode is over and
    ``reset()`` starts a new one."""

    def __init__(
        self,
        name: str,
        run: Callable[[int], int],
        reset: Callable[[], object],
        ended: Callable[[], bool] = lambda: False,
    ) -> None:
        self.name = name
        self.run = run
        self.reset = reset
        self.ended = ended
        self.samples: list[float] = []  # seconds per step, one per timed block
        self.resets = 0

    def block(self, n: int) -> float:
        """Seconds per step over ``n`` steps; resets are not timed."""
        done, elapsed = 0, 0.0
        run, clock = self.run, time.perf_counter
        while done < n:
            t0 = clock()
            k = run(n - done)
            elapsed += clock() - t0
            done += k
            if self.ended():
                self.reset()
                self.resets += 1
        return elapsed / n


def formation_env_system(name: str, **kwargs) -> System:
    env = leader_follower_v0.parallel_env(
        formation="triangle", leader="circle", max_cycles=10**9, **kwargs
    )
    env.reset(seed=0)
    actions = {a: np.array(FOLLOWER_ACTION, dtype=np.float32) for a in env.agents}

    def run(n: int) -> int:
        step = env.step
        for k in range(n):
            step(actions)
            if not env.agents:
                return k + 1
        return n

    return System(name, run, lambda: env.reset(seed=0), lambda: not env.agents)


class BarePymunk:
    """Three robots in raw pymunk, set up and stepped like ``PymunkWorld`` (no env glue)."""

    def __init__(self, substeps: int) -> None:
        self.substeps = substeps
        self.h = DT / substeps
        # the env's triangle start (leader at the origin) and its steady commands
        self.poses = [(0.0, 0.0, 0.0), (-0.4730127018922193, 0.25, 0.0), (-0.4730127018922193, -0.25, 0.0)]
        self.v = [0.1, FOLLOWER_ACTION[0], FOLLOWER_ACTION[0]]
        self.omega = [0.1, FOLLOWER_ACTION[1], FOLLOWER_ACTION[1]]
        self.n = len(self.poses)
        self.reset()

    def reset(self) -> None:
        space = pymunk.Space()
        space.collision_slop = COLLISION_SLOP
        space.collision_bias = (1.0 - CONTACT_CORRECTION) ** (1.0 / self.h)
        space.iterations = SOLVER_ITERATIONS
        moment = pymunk.moment_for_circle(MASS, 0.0, RADIUS)
        self.bodies, self.controls = [], []
        for x, y, theta in self.poses:
            body = pymunk.Body(MASS, moment)
            body.position = (x, y)
            body.angle = theta
            shape = pymunk.Circle(body, RADIUS)
            shape.friction = 0.3
            shape.elasticity = 0.0
            control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            control.position = body.position
            pivot = pymunk.PivotJoint(control, body, (0.0, 0.0), (0.0, 0.0))
            pivot.max_bias = 0.0
            pivot.max_force = TRACTION_FORCE
            gear = pymunk.GearJoint(control, body, 0.0, 1.0)
            gear.max_bias = 0.0
            gear.max_force = TRACTION_TORQUE
            space.add(body, shape, control, pivot, gear)
            self.bodies.append(body)
            self.controls.append(control)
        self.space = space
        self.x = [0.0] * self.n
        self.y = [0.0] * self.n
        self.theta = [0.0] * self.n

    def step(self) -> None:
        h = self.h
        half_h = 0.5 * h
        bodies, controls, space = self.bodies, self.controls, self.space
        v, omega = self.v, self.omega
        for _ in range(self.substeps):
            for i in range(self.n):
                body = bodies[i]
                w = omega[i]
                mid = body.angle + body.angular_velocity * h + w * half_h
                half = w * half_h
                chord = v[i] * (math.sin(half) / half if abs(half) > 1e-9 else 1.0)
                control = controls[i]
                control.velocity = (chord * math.cos(mid), chord * math.sin(mid))
                control.angular_velocity = w
            space.step(h)
        x, y, theta = self.x, self.y, self.theta
        for i, body in enumerate(bodies):
            x[i], y[i] = body.position
            theta[i] = body.angle


def bare_pymunk_system(name: str, substeps: int) -> System:
    world = BarePymunk(substeps)

    def run(n: int) -> int:
        step = world.step
        for _ in range(n):
            step()
        return n

    return System(name, run, world.reset)


SPREAD_VERSIONS = ("simple_spread_v4", "simple_spread_v3")  # newest first; mpe2 1.2 renamed v3 to v4


def load_spread(versions: tuple[str, ...] = SPREAD_VERSIONS) -> tuple[object | None, str]:
    """MPE2's ``simple_spread`` module, the newest of ``versions`` the installed mpe2 has.

    Returns ``(module, name)``, e.g. ``(mpe2.simple_spread_v4, "simple_spread_v4")``, or
    ``(None, reason)`` when mpe2 is missing or has none of ``versions``."""
    try:
        import mpe2
    except ImportError as err:
        return None, f"MPE2 skipped: mpe2 is not importable ({err})"
    for name in versions:
        try:
            return importlib.import_module(f"mpe2.{name}"), name
        except ModuleNotFoundError as err:
            if err.name != f"mpe2.{name}":
                raise  # the module exists but one of its own imports failed: say so
    have = getattr(mpe2, "__version__", None) or version("mpe2")
    return None, f"MPE2 skipped: mpe2 {have} has none of {', '.join(versions)}"


def mpe2_system() -> tuple[System | None, str]:
    """The MPE2 system, named after the ``simple_spread`` version it runs, and a note saying
    which module ran, or why MPE2 is skipped."""
    module, name = load_spread()
    if module is None:
        return None, name
    env = module.parallel_env(N=3, max_cycles=10**9, continuous_actions=False)
    env.reset(seed=0)
    actions = {a: 0 for a in env.agents}  # Discrete(5): 0 = no move

    def run(n: int) -> int:
        step = env.step
        for k in range(n):
            step(actions)
            if not env.agents:
                return k + 1
        return n

    note = f"MPE2 peer: `mpe2.{name}` (mpe2 {version('mpe2')})"
    return System(f"MPE2 {name} (N=3)", run, lambda: env.reset(seed=0), lambda: not env.agents), note


# --- measurement ------------------------------------------------------------------------


def measure(systems: list[System], rounds: int, steps: int, warmup: int) -> None:
    for s in systems:
        s.block(warmup)
    for r in range(rounds):
        shift = r % len(systems)
        for s in systems[shift:] + systems[:shift]:
            gc.collect()
            s.samples.append(s.block(steps))


def median(s: System) -> float:
    return statistics.median(s.samples)


def spread(s: System) -> tuple[float, float]:
    if len(s.samples) < 2:
        return s.samples[0], s.samples[0]
    q = statistics.quantiles(s.samples, n=4)
    return q[0], q[2]






def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


# --- report -----------------------------------------------------------------------------


def build_report(args, systems, keys, mpe_note, elapsed, command) -> tuple[str, str]:
    """Returns (text for the terminal, markdown section)."""
    rows = []
    for s in systems:
        t = median(s)
        lo, hi = spread(s)
        rows.append((s.name, 1.0 / t, t * 1e6, lo * 1e6, hi * 1e6, s.resets))

    env_t = median(keys["env"])
    bare_t = median(keys["bare"])
    ratios = []  # (description, value string, target string, verdict)
    overhead = env_t / bare_t
    ratios.append((
        f"env(pymunk) / bare pymunk, time per step (substeps={args.substeps})",
        f"{overhead:.2f}×",
        f"≤ {TARGET_PHYSICS_OVERHEAD:g}×",
        verdict(overhead <= TARGET_PHYSICS_OVERHEAD),
    ))
    if "mpe" in keys:
        mpe_t = median(keys["mpe"])
        speedup = mpe_t / env_t
        ratios.append((
            f"env(pymunk) steps/s ÷ MPE2 steps/s (substeps={args.substeps})",
            f"{speedup:.2f}×",
            f"≥ {TARGET_MPE_SPEEDUP:g}×",
            verdict(speedup >= TARGET_MPE_SPEEDUP),
        ))
        kin = mpe_t / median(keys["kin"])
        ratios.append(("env(kinematic) steps/s ÷ MPE2 steps/s", f"{kin:.2f}×", "—", "—"))
    else:
        ratios.append(("env(pymunk) steps/s ÷ MPE2 steps/s", "n/a", f"≥ {TARGET_MPE_SPEEDUP:g}×", "SKIPPED"))
        ratios.append(("env(kinematic) steps/s ÷ MPE2 steps/s", "n/a", "—", "SKIPPED"))
    if "env5" in keys and "bare5" in keys:
        r5 = median(keys["env5"]) / median(keys["bare5"])
        ratios.append(("env(pymunk) / bare pymunk, time per step (substeps=5)", f"{r5:.2f}×", "—", "—"))
    if "env5" in keys and "mpe" in keys:
        s5 = median(keys["mpe"]) / median(keys["env5"])
        ratios.append(("env(pymunk) steps/s ÷ MPE2 steps/s (substeps=5)", f"{s5:.2f}×", "—", "—"))

    machine = machine_facts("pymunk", "numpy", "pettingzoo", "mpe2")
    method = (
        f"{args.rounds} rounds × {args.steps} steps per system, round-robin (order rotated "
        f"each round), {args.warmup} warm-up steps each, gc.collect() before every block; "
        "median over rounds of the time per step (time.perf_counter); resets not timed."
    )

    # terminal
    name_w = max(len(r[0]) for r in rows)
    out = [f"{'system':<{name_w}}  {'steps/s':>10}  {'µs/step':>9}  {'IQR µs/step':>17}  resets"]
    for name, sps, us, lo, hi, resets in rows:
        out.append(f"{name:<{name_w}}  {sps:>10,.0f}  {us:>9.2f}  {lo:>7.2f} – {hi:<7.2f}  {resets:>6}")
    out.append("")
    desc_w = max(len(r[0]) for r in ratios)
    for desc, value, target, ok in ratios:
        out.append(f"{desc:<{desc_w}}  {value:>8}  target {target:<6}  {ok}")
    if mpe_note:
        out.append(mpe_note)
    out.append("")
    out.append(method)
    out.append(f"wall time {elapsed:.1f} s")
    text = "\n".join(out)

    # markdown
    md = section_head("step_throughput", "Step throughput (`benchmarks/step_throughput.py`)", machine)
    md += [
        "",
        "Systems: `leader_follower_v0.parallel_env(formation=\"triangle\", leader=\"circle\", "
        f"max_cycles=10**9, physics_substeps=…)` with constant actions {FOLLOWER_ACTION}, "
        "`dynamics=\"pymunk\"` and `\"kinematic\"`; a bare pymunk loop doing the physics work of "
        "the env's world (3 discs, pivot + gear joints to kinematic control bodies, control "
        "update every substep, poses read back); MPE2 "
        + (f"`{keys['mpe'].name.split()[1]}.parallel_env(N=3, continuous_actions=False)` "
           if "mpe" in keys else "`simple_spread` (not run) ")
        + "with constant no-op actions.",
        "",
        "The bare loop uses pymunk's public API (`Body` properties, `Space.step`). The env's "
        "world calls the same Chipmunk functions through pymunk's CFFI handles, skipping those "
        "Python layers, so its physics costs less than the bare loop's: at 5 substeps, where "
        "physics dominates, the whole env is about as fast as the bare loop.",
        "",
        f"Method: {method}",
        "",
        "| system | steps/s | µs/step | IQR µs/step |",
        "|---|---:|---:|---:|",
    ]
    md += [f"| {name} | {sps:,.0f} | {us:.2f} | {lo:.2f} – {hi:.2f} |" for name, sps, us, lo, hi, _ in rows]
    md += ["", "| ratio | value | target | result |", "|---|---:|---:|---|"]
    md += [f"| {d} | {v} | {t} | {ok} |" for d, v, t, ok in ratios]
    if mpe_note:
        md += ["", mpe_note]
    md += ["", *section_foot("step_throughput", command)]
    return text, "\n".join(md) + "\n"




# --- main -------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--rounds", type=int, default=None, help="timed rounds per system (default 20; quick: 3)")
    p.add_argument("--steps", type=int, default=None, help="steps per timed block (default 2000; quick: 200)")
    p.add_argument("--warmup", type=int, default=None, help="warm-up steps per system (default 2000; quick: 100)")
    p.add_argument("--substeps", type=int, default=1, help="physics_substeps of the compared env (default 1); "
                   "the default physics_substeps=5 is reported as extra rows")
    p.add_argument("--quick", action="store_true", help="smoke run: few short rounds, does not write RESULTS.md")
    p.add_argument("--no-write", action="store_true", help=f"do not update {RESULTS.name}")
    args = p.parse_args(argv)
    if args.rounds is None:
        args.rounds = 3 if args.quick else 20
    if args.steps is None:
        args.steps = 200 if args.quick else 2000
    if args.warmup is None:
        args.warmup = 100 if args.quick else 2000
    if args.rounds < 1 or args.steps < 1 or args.warmup < 0 or args.substeps < 1:
        p.error("--rounds, --steps and --substeps must be ≥ 1, --warmup ≥ 0")

    sub = args.substeps
    keys: dict[str, System] = {
        "bare": bare_pymunk_system(f"bare pymunk (substeps={sub})", sub),
        "env": formation_env_system(f"env pymunk (substeps={sub})", dynamics="pymunk", physics_substeps=sub),
        "kin": formation_env_system("env kinematic", dynamics="kinematic", physics_substeps=sub),
    }
    if sub != 5:
        keys["bare5"] = bare_pymunk_system("bare pymunk (substeps=5)", 5)
        keys["env5"] = formation_env_system("env pymunk (substeps=5)", dynamics="pymunk", physics_substeps=5)
    mpe, mpe_note = mpe2_system()
    if mpe is not None:
        keys["mpe"] = mpe
    systems = list(keys.values())

    t0 = time.perf_counter()
    measure(systems, args.rounds, args.steps, args.warmup)
    elapsed = time.perf_counter() - t0

    command = " ".join(["python benchmarks/step_throughput.py", *map(shlex.quote, argv)])
    text, section = build_report(args, systems, keys, mpe_note, elapsed, command)
    print(text)
    if not (args.quick or args.no_write):
        write_section("step_throughput", section)
        print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
