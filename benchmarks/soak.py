"""Soak run of ``leader_follower_v0``: a million env steps with resets; memory, throughput, determinism.

Two env configurations run side by side, ``--steps`` env steps in all (default
1,000,000, half each), split into ``--chunks`` chunks (default 20):

* ``default``: ``leader_follower_v0.parallel_env(max_cycles=300)`` (triangle,
  circle leader, pymunk, in formation at the start, 15 s episodes), every
  follower's ``(v, ω)`` drawn uniformly from the action box by a seeded stream
  (one generator per episode, seeded with ``[seed, episode]``);
* ``mixed``: ``baselines.rl.tasks.DEFAULT_TASK.make_env(dynamics="pymunk",
  max_cycles=200)`` (the training task's mixed leader programs and starts, in
  pymunk, 10 s episodes), driven by the navigation-function policy
  ``baselines.make_policy("nf", env)``, reset with every episode.

An episode ends by truncation, contact or a robot leaving the arena and the
next one starts with ``env.reset()`` (the env's own seeded stream after one
``reset(seed=…)``), so the run holds thousands of resets. Every step's
observations and rewards are hashed into a digest per episode and into one
checksum of the whole run. Each chunk alternates blocks of ``--block`` steps of
the two configurations (the order rotates every block); the loop timed is the
whole loop: actions, ``env.step``, hashing, resets.

Per chunk it reports each configuration's steps/s, over the CPU time of the
process in its blocks (``time.process_time``, which does not count time spent
waiting for a core on a shared machine) and over the wall time, and at the
chunk's end, after ``gc.collect()``: the resident set size (``/proc/self/statm``),
the memory blocks Python's allocator holds (``sys.getallocatedblocks``) and the
objects the garbage collector tracks. Then:

* memory flat: RSS growth from the end of the first chunk to the end of the
  last below 5 MiB;
* no objects piling up: Python allocator blocks and objects tracked by the
  garbage collector gained over the second half of the run below 50 per 1,000
  episodes (the allocator's and numpy's caches and free lists fill during the
  first episodes; anything leaked per reset gains at least 1,000);
* Python heap flat: in a separate, untimed pass after the soak (``tracemalloc``
  slows every allocation), the envs go on for ``--heap-steps`` more steps each;
  the memory ``tracemalloc`` traces grows by less than 64 KiB from the end of
  the pass's first chunk to its end (the sites that grew most are listed);
* throughput steady: the median CPU-time steps/s of the last 3 chunks over that
  of the first 3 at least 0.9, per configuration (ratios within one run);
* determinism: (a) a fresh env of each configuration replays the first and the
  last ``--replay`` episodes and gives the same digests (a fresh env reaches
  episode ``k`` by ``k`` bare resets: an episode depends on the seeded stream of
  its reset alone); with ``--quick`` the whole run is replayed and the
  whole-run checksums compared. (b) After everything, episodes from
  ``reset(seed=s)`` in the soaked env (with the soaked policy) and in a fresh
  env (fresh policy) are compared bit for bit: observations, rewards,
  terminations, truncations and infos of every step.

Run from the repository root::

    python benchmarks/soak.py            # full run, writes benchmarks/RESULTS.md and benchmarks/soak.png
    python benchmarks/soak.py --quick    # smoke run, prints only

The results go into this script's section of ``benchmarks/RESULTS.md``
(between the ``soak`` markers; other sections are kept) and the plot of
steps/s and RSS against steps into ``benchmarks/soak.png``.
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import os
import shlex
import statistics
import struct
import sys
import time
import tracemalloc
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from _common import RESULTS, machine_facts, section_foot, section_head, write_section

from formation_env import leader_follower_v0
from formation_env.apps.rollout import ProgressBar

PLOT = RESULTS.parent / "soak.png"
ROOT = RESULTS.parent.parent

TARGET_RSS_GROWTH = 5 * 2**20  # bytes, end of the first chunk to the end
TARGET_HEAP_GROWTH = 64 * 2**10  # bytes traced by tracemalloc, end of the heap pass's first chunk to its end
#: allocator blocks or gc objects gained per episode over the second half of the run (a leak of
#: anything per reset gains at least one)
TARGET_GROWTH_PER_EPISODE = 0.05
TARGET_THROUGHPUT = 0.9  # last chunks' steps/s ÷ first chunks'
EDGE_CHUNKS = 3  # chunks at each end compared for throughput
CHECK_SEEDS = (1000, 1001, 1002)  # episodes compared between the soaked and a fresh env
CHECK_STREAM = 2**32  # action stream of the check episodes (no soak episode has this index)
MiB = 2**20


# --- the configurations -------------------------------------------------------------------------


class RandomActions:
    """Uniform ``(v, ω)`` in the action box for every follower; episode ``k``'s actions come from
    ``numpy.random.default_rng([seed, k])``, drawn for the whole episode at its start."""

    def __init__(self, env: Any, seed: int) -> None:
        self.agents = list(env.possible_agents)
        space = env.action_space(self.agents[0])
        self.low, self.high = space.low, space.high
        self.length = env.unwrapped.spec.max_cycles
        self.seed = seed
        self._rows: Any = iter(())

    def start(self, stream: int) -> None:
        rng = np.random.default_rng([self.seed, stream])
        table = rng.uniform(self.low, self.high, size=(self.length, len(self.agents), 2)).astype(np.float32)
        self._rows = iter(table)

    def act(self, observations: dict, infos: dict) -> dict:
        return dict(zip(self.agents, next(self._rows)))


class PolicyActions:
    """A policy of :func:`baselines.make_policy`, reset at the start of every episode."""

    def __init__(self, env: Any, name: str) -> None:
        from baselines import make_policy

        self.policy = make_policy(name, env)
        self.act = self.policy

    def start(self, stream: int) -> None:
        self.policy.reset(stream)


@dataclass(frozen=True)
class Config:
    key: str
    env_code: str  # how the env is built, for the report
    actions: str  # where the actions come from, for the report
    make_env: Callable[[], Any]
    make_actor: Callable[[Any, int], Any]
    seed: int


def _mixed_env() -> Any:
    from baselines.rl.tasks import DEFAULT_TASK

    return DEFAULT_TASK.make_env(dynamics="pymunk", max_cycles=200)


CONFIGS = (
    Config(
        key="default",
        env_code="leader_follower_v0.parallel_env(max_cycles=300)",
        actions="uniform random actions from a seeded stream",
        make_env=lambda: leader_follower_v0.parallel_env(max_cycles=300),
        make_actor=lambda env, seed: RandomActions(env, seed),
        seed=0,
    ),
    Config(
        key="mixed",
        env_code='baselines.rl.tasks.DEFAULT_TASK.make_env(dynamics="pymunk", max_cycles=200)',
        actions='baselines.make_policy("nf", env)',
        make_env=_mixed_env,
        make_actor=lambda env, seed: PolicyActions(env, "nf"),
        seed=1,
    ),
)


# --- one configuration's stream of episodes ------------------------------------------------------

_REWARDS = {}  # struct packers of the rewards of n followers


def _packer(n: int) -> Callable[..., bytes]:
    if n not in _REWARDS:
        _REWARDS[n] = struct.Struct(f"<{n}d").pack
    return _REWARDS[n]


class Runner:
    """One env and its actions: steps on through episodes, resetting as they end, and hashes
    every step's observations and rewards. Keeps the digests of the first and last ``keep``
    episodes (constant memory) and folds every digest into a checksum of the whole run."""

    def __init__(self, config: Config, keep: int) -> None:
        self.config = config
        self.env = config.make_env()
        self.actor = config.make_actor(self.env, config.seed)
        self.agents = list(self.env.possible_agents)
        self.pack = _packer(len(self.agents))
        self.keep = keep
        self.steps = 0  # every step taken
        self.episode = -1  # index of the current episode
        self.ended = 0  # episodes ended
        self.terminated = 0  # of which by contact or leaving the arena
        self.first: list[tuple[int, bytes]] = []
        self.last: deque[tuple[int, bytes]] = deque(maxlen=keep)
        self.run_hash = hashlib.blake2b(digest_size=16)
        self.done = False  # the current episode is over and not yet reset
        self.last_digest = b""
        self._begin(config.seed)

    def _begin(self, seed: int | None = None) -> None:
        self.episode += 1
        self.obs, self.infos = self.env.reset(seed=seed)
        self.actor.start(self.episode)
        self.ep_hash = hashlib.blake2b(digest_size=16)
        self.ep_steps = 0
        self.done = False
        for a in self.agents:
            self.ep_hash.update(self.obs[a])

    def _end(self, terminated: bool) -> bytes:
        self.ep_hash.update(struct.pack("<q?", self.ep_steps, terminated))
        digest = self.ep_hash.digest()
        self.ended += 1
        self.terminated += terminated
        if len(self.first) < self.keep:
            self.first.append((self.episode, digest))
        self.last.append((self.episode, digest))
        self.run_hash.update(digest)
        self.last_digest = digest
        self.done = True
        return digest

    def run(self, n: int, stop_at_end: bool = False) -> int:
        """Take ``n`` steps (fewer with ``stop_at_end`` when the episode ends); returns the steps taken."""
        if self.done:
            self._begin()
        env, step, act, agents, pack = self.env, self.env.step, self.actor.act, self.agents, self.pack
        obs, infos, update, ep_steps = self.obs, self.infos, self.ep_hash.update, self.ep_steps
        taken = 0
        while taken < n:
            obs, rewards, terms, truncs, infos = step(act(obs, infos))
            taken += 1
            ep_steps += 1
            for a in agents:
                update(obs[a])
            update(pack(*rewards.values()))
            if not env.agents:
                self.ep_steps = ep_steps
                self._end(bool(terms[agents[0]]))
                if stop_at_end:
                    break
                self._begin()
                obs, infos, update, ep_steps = self.obs, self.infos, self.ep_hash.update, 0
        self.obs, self.infos, self.ep_steps = obs, infos, ep_steps
        self.steps += taken
        return taken

    def checksum(self) -> str:
        """Every step so far: the digests of the ended episodes and the current one's hash so far."""
        h = hashlib.blake2b(self.run_hash.digest(), digest_size=16)
        h.update(self.ep_hash.digest())
        h.update(struct.pack("<qq", self.steps, self.ep_steps))
        return h.hexdigest()

    def skip_to(self, episode: int) -> None:
        """Reset without stepping until episode ``episode`` has started."""
        if episode < self.episode or (episode == self.episode and (self.ep_steps or self.done)):
            raise ValueError(f"episode {episode} is behind the current one ({self.episode})")
        while self.episode < episode:
            self._begin()

    def play_episode(self) -> bytes:
        """Run the current episode to its end; its digest."""
        while not self.done:
            self.run(10**9, stop_at_end=True)
        return self.last_digest


# --- measurement ----------------------------------------------------------------------------------

try:
    _PAGE = os.sysconf("SC_PAGE_SIZE")
except (AttributeError, ValueError, OSError):
    _PAGE = 4096


def rss() -> int:
    """Resident set size of this process (bytes); the peak where ``/proc`` is missing."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            return int(f.read().split()[1]) * _PAGE
    except OSError:
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak if sys.platform == "darwin" else peak * 1024


def peak_rss() -> int | None:
    try:
        import resource
    except ImportError:
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024


def split(total: int, size: int) -> list[int]:
    """``total`` as blocks of at most ``size``, as even as possible."""
    count = max(1, -(-total // size))
    base, extra = divmod(total, count)
    return [base + (i < extra) for i in range(count)]


def soak(runners: list[Runner], chunks: int, per_chunk: int, block: int, progress: bool) -> list[dict]:
    """``chunks`` chunks of ``per_chunk`` steps of every runner, in alternating blocks; one row per chunk.

    The figures go into arrays allocated up front, so the run's own records do not grow the
    heap that is measured."""
    keys = [r.config.key for r in runners]
    steps, rss_end, blocks_end, objects_end = (np.zeros(chunks, dtype=np.int64) for _ in range(4))
    busy = {k: np.zeros(chunks) for k in keys}  # CPU seconds in the chunk's blocks
    wall = {k: np.zeros(chunks) for k in keys}
    episodes = {k: np.zeros(chunks, dtype=np.int64) for k in keys}
    sizes = split(per_chunk, block)
    bar = ProgressBar(chunks * per_chunk * len(runners), "soak", enabled=progress)
    done = 0
    clock, cpu = time.perf_counter, time.process_time
    for c in range(chunks):
        for r in runners:
            episodes[r.config.key][c] = -r.ended
        for b, n in enumerate(sizes):
            shift = (c * len(sizes) + b) % len(runners)
            for r in runners[shift:] + runners[:shift]:
                t0, c0 = clock(), cpu()
                r.run(n)
                c1 = cpu()
                wall[r.config.key][c] += clock() - t0
                busy[r.config.key][c] += c1 - c0
                done += n
                bar.update(done)
        for r in runners:
            episodes[r.config.key][c] += r.ended
        steps[c] = done
        gc.collect()
        rss_end[c] = rss()
        blocks_end[c] = sys.getallocatedblocks()
        objects_end[c] = len(gc.get_objects())
    bar.close(done)
    rows = []
    for c in range(chunks):
        row: dict[str, Any] = {"chunk": c + 1, "steps": int(steps[c]), "rss": int(rss_end[c]),
                               "blocks": int(blocks_end[c]), "objects": int(objects_end[c])}
        for k in keys:
            row[k] = {"cpu": per_chunk / busy[k][c], "wall": per_chunk / wall[k][c], "episodes": int(episodes[k][c])}
        rows.append(row)
    return rows


def heap_pass(runners: list[Runner], chunks: int, per_chunk: int) -> dict:
    """Run on with ``tracemalloc`` tracing; traced memory at every chunk's end (after ``gc.collect()``)."""
    gc.collect()
    tracemalloc.start()
    traced, base, first = [], 0, None
    episodes = sum(r.ended for r in runners)
    for c in range(chunks):
        for r in runners:
            r.run(per_chunk)
        gc.collect()
        if c == 0:
            first = tracemalloc.take_snapshot()  # traced itself: read the base after it
            episodes = sum(r.ended for r in runners)
            base = tracemalloc.get_traced_memory()[0]
        traced.append(tracemalloc.get_traced_memory()[0])
    last = tracemalloc.take_snapshot()
    tracemalloc.stop()
    ignore = [tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, "<frozen importlib.*")]
    ignore.append(tracemalloc.Filter(False, __file__))  # the run's own, constant-size records
    grown = [
        s for s in last.filter_traces(ignore).compare_to(first.filter_traces(ignore), "lineno") if s.size_diff > 0
    ]
    return {
        "traced": traced,
        "growth": traced[-1] - base,
        "episodes": sum(r.ended for r in runners) - episodes,
        "steps": (chunks - 1) * per_chunk * len(runners),
        "top": [(_site(s.traceback[0]), s.size_diff, s.count_diff) for s in grown[:3]],
    }


def _site(frame: tracemalloc.Frame) -> str:
    """``file:line``, the file relative to the repository root where it lies inside it."""
    path = Path(frame.filename)
    try:
        path = path.resolve().relative_to(ROOT)
    except ValueError:
        pass
    return f"{path}:{frame.lineno}"


def canonical(x: Any) -> bytes:
    """Bytes that are equal exactly when two step results are bit-identical."""
    if isinstance(x, np.ndarray):
        return b"A" + x.dtype.str.encode() + repr(x.shape).encode() + x.tobytes()
    if isinstance(x, (bool, np.bool_)):
        return b"T" if x else b"F"
    if isinstance(x, (float, np.floating)):
        return b"f" + struct.pack("<d", float(x))
    if isinstance(x, (int, np.integer)):
        return b"i" + str(int(x)).encode()
    if isinstance(x, str):
        return b"s" + x.encode() + b"\0"
    if isinstance(x, dict):
        return b"{" + b"".join(canonical(k) + canonical(v) for k, v in x.items()) + b"}"
    if isinstance(x, (tuple, list)):
        return b"(" + b"".join(canonical(v) for v in x) + b")"
    if x is None:
        return b"N"
    raise TypeError(f"cannot compare {type(x).__name__}")


def transcript(env: Any, actor: Any, seed: int) -> list[bytes]:
    """The reset and every step of one episode from ``reset(seed=seed)``, as canonical bytes."""
    obs, infos = env.reset(seed=seed)
    actor.start(CHECK_STREAM)
    out = [canonical((obs, infos))]
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step(actor.act(obs, infos))
        out.append(canonical((obs, rewards, terms, truncs, infos)))
    return out


def compare_fresh(runner: Runner) -> dict:
    """Episodes from ``CHECK_SEEDS`` in the soaked env and actions against a fresh env and actions."""
    fresh_env = runner.config.make_env()
    fresh_actor = runner.config.make_actor(fresh_env, runner.config.seed)
    steps, mismatch = 0, None
    for seed in CHECK_SEEDS:
        soaked = transcript(runner.env, runner.actor, seed)
        fresh = transcript(fresh_env, fresh_actor, seed)
        steps += len(fresh) - 1
        if soaked != fresh and mismatch is None:
            at = next((i for i, (a, b) in enumerate(zip(soaked, fresh)) if a != b), min(len(soaked), len(fresh)))
            mismatch = f"seed {seed}: first difference at step {at} ({len(soaked) - 1} vs {len(fresh) - 1} steps)"
    runner.done = True  # the soak's episode was abandoned: the next run() resets
    return {"steps": steps, "episodes": len(CHECK_SEEDS), "mismatch": mismatch}


def replay_edges(runner: Runner) -> dict:
    """A fresh env replays the soak's first and last kept episodes; their digests must match."""
    wanted = sorted(set(runner.first) | set(runner.last))
    fresh = Runner(runner.config, keep=0)
    bad = []
    for episode, digest in wanted:
        fresh.skip_to(episode)
        if fresh.play_episode() != digest:
            bad.append(episode)
    return {"episodes": [e for e, _ in wanted], "bad": bad}


def replay_all(runner: Runner, steps: int, checksum: str) -> dict:
    """A fresh env runs the same ``steps``; the whole-run checksums must match."""
    fresh = Runner(runner.config, keep=0)
    fresh.run(steps)
    return {"steps": steps, "same": fresh.checksum() == checksum}


# --- report ----------------------------------------------------------------------------------------


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def edge_ratio(rows: list[dict], key: str, clock: str) -> float:
    k = min(EDGE_CHUNKS, max(1, len(rows) // 2))
    head = statistics.median(r[key][clock] for r in rows[:k])
    tail = statistics.median(r[key][clock] for r in rows[-k:])
    return tail / head


def plot(rows: list[dict], keys: list[str], path: Path) -> None:
    from formation_env.apps.plotting import new_figure

    fig = new_figure((8.0, 6.0))
    top, bottom = fig.subplots(2, 1, sharex=True)
    steps = np.array([r["steps"] for r in rows]) / 1e3
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red")
    for key, colour in zip(keys, colours):
        top.plot(steps, [r[key]["cpu"] for r in rows], "o-", color=colour, ms=3, label=f"{key} (CPU time)")
        top.plot(steps, [r[key]["wall"] for r in rows], "--", color=colour, lw=1, alpha=0.7, label=f"{key} (wall time)")
    top.set_ylabel("steps/s of each configuration")
    top.set_ylim(bottom=0)
    top.grid(alpha=0.3)
    top.legend(loc="lower right", fontsize="small", ncols=2)
    top.set_title("Soak run: throughput and memory at the end of every chunk")
    mem = np.array([r["rss"] for r in rows]) / MiB
    bottom.plot(steps, mem, "o-", color="black", ms=3, label="RSS")
    bottom.axhline(mem[0] + TARGET_RSS_GROWTH / MiB, color="tab:red", ls=":", lw=1,
                   label=f"first chunk + {TARGET_RSS_GROWTH / MiB:g} MiB (target bound)")
    low = min(mem.min(), mem[0]) - 1.0
    bottom.set_ylim(low, max(mem.max(), mem[0] + TARGET_RSS_GROWTH / MiB) + 1.0)
    bottom.set_ylabel("resident set size (MiB)")
    bottom.set_xlabel("env steps, both configurations (thousands)")
    bottom.grid(alpha=0.3)
    bottom.set_xlim(0, steps[-1] * 1.03)
    bottom.legend(loc="center left", fontsize="small")
    fig.savefig(path, dpi=110)


def build_report(args, runners, rows, heap, checks, elapsed, loads, plot_name, command) -> tuple[str, str]:
    keys = [r.config.key for r in runners]
    per_config = args.steps // len(runners)
    first, last = rows[0], rows[-1]
    k = min(EDGE_CHUNKS, max(1, len(rows) // 2))

    ratios = []  # (description, value, target, result)
    growth = last["rss"] - first["rss"]
    ratios.append(("RSS growth, end of chunk 1 → end of the last chunk", f"{growth / MiB:+.2f} MiB",
                   f"< {TARGET_RSS_GROWTH / MiB:g} MiB", verdict(growth < TARGET_RSS_GROWTH)))
    mid = rows[len(rows) // 2 - 1]
    episodes = sum(row[key]["episodes"] for row in rows[len(rows) // 2:] for key in keys)
    for name, label in (("blocks", "Python allocator blocks"), ("objects", "objects tracked by gc")):
        ratios.append((f"{label}, end of chunk 1 → end", f"{last[name] - first[name]:+,}", "—", "—"))
        rate = 1000 * (last[name] - mid[name]) / max(1, episodes)
        ratios.append((
            f"{label}, end of chunk {mid['chunk']} → end ({episodes:,} episodes)",
            f"{last[name] - mid[name]:+,} ({rate:+.1f} per 1,000 episodes)",
            f"< {TARGET_GROWTH_PER_EPISODE * 1000:g} per 1,000 episodes",
            verdict(rate < 1000 * TARGET_GROWTH_PER_EPISODE),
        ))
    per_episode = heap["growth"] / heap["episodes"] if heap["episodes"] else 0.0
    ratios.append((
        f"tracemalloc growth over {heap['steps']:,} steps, {heap['episodes']:,} episodes (heap pass)",
        f"{heap['growth'] / 1024:+.1f} KiB ({per_episode:+.1f} B/episode)",
        f"< {TARGET_HEAP_GROWTH / 1024:g} KiB", verdict(heap["growth"] < TARGET_HEAP_GROWTH),
    ))
    for key in keys:
        r = edge_ratio(rows, key, "cpu")
        ratios.append((f"{key}: steps/s (CPU time), last {k} chunks ÷ first {k} (medians)", f"{r:.3f}",
                       f"≥ {TARGET_THROUGHPUT:g}", verdict(r >= TARGET_THROUGHPUT)))
        ratios.append((f"{key}: steps/s (wall time), last {k} chunks ÷ first {k} (medians)",
                       f"{edge_ratio(rows, key, 'wall'):.3f}", "—", "—"))
    for key in keys:
        c = checks[key]
        e = c["edges"]
        ratios.append((f"{key}: fresh env replays episodes {_ranges(e['episodes'])}",
                       "same digests" if not e["bad"] else f"{len(e['bad'])} differ (first: {e['bad'][0]})",
                       "identical", verdict(not e["bad"])))
        if "whole" in c:
            w = c["whole"]
            ratios.append((f"{key}: fresh env replays the whole run ({w['steps']:,} steps)",
                           "same checksum" if w["same"] else "checksums differ", "identical", verdict(w["same"])))
        f = c["fresh"]
        ratios.append((f"{key}: soaked vs fresh env, {f['episodes']} episodes from reset(seed) ({f['steps']:,} steps)",
                       "bit-identical" if f["mismatch"] is None else f["mismatch"], "identical",
                       verdict(f["mismatch"] is None)))

    totals = []
    for r in runners:
        key = r.config.key
        totals.append((key, r.steps, r.ended, r.terminated, checks[key]["checksum"]))
    peak = peak_rss()
    notes = [
        f"load average (1 min) at start {loads[0]:.2f}, at end {loads[1]:.2f}",
        f"peak RSS {peak / MiB:.1f} MiB (with the heap pass's tracemalloc snapshots)" if peak
        else "peak RSS not available",
        f"wall time {elapsed['all']:.0f} s (soak {elapsed['soak']:.0f} s, heap pass {elapsed['heap']:.0f} s, "
        f"determinism checks {elapsed['checks']:.0f} s)",
    ]
    if max(loads) > 0.5 * (os.cpu_count() or 1):
        notes.append("the machine was busy with other work during the run: wall-time rates are noisy, "
                     "CPU-time rates less so")
    if args.quick:
        notes.append("quick run: too short for the allocator's caches to settle, so its block counts still grow; "
                     "the full run's second half is the measure")
    if heap["top"]:
        notes.append("sites (outside this script) whose traced memory grew most in the heap pass: " + "; ".join(
            f"{site} {size:+,} B ({count:+,} blocks)" for site, size, count in heap["top"]))

    # terminal
    head = f"{'chunk':>5} {'steps':>10}"
    for key in keys:
        head += f" {key + ' cpu/s':>14} {key + ' wall/s':>15} {'eps':>5}"
    head += f" {'RSS MiB':>8} {'blocks':>9} {'objects':>9}"
    out = [head]
    for row in rows:
        line = f"{row['chunk']:>5} {row['steps']:>10,}"
        for key in keys:
            line += f" {row[key]['cpu']:>14,.0f} {row[key]['wall']:>15,.0f} {row[key]['episodes']:>5}"
        line += f" {row['rss'] / MiB:>8.1f} {row['blocks']:>9,} {row['objects']:>9,}"
        out.append(line)
    out.append("")
    width = max(len(d) for d, *_ in ratios)
    out += [f"{d:<{width}}  {v:>14}  target {t:<9}  {ok}" for d, v, t, ok in ratios]
    out.append("")
    out += [f"{key}: {steps:,} steps, {ended:,} episodes ended ({term:,} by contact or leaving the arena), "
            f"checksum {cs}" for key, steps, ended, term, cs in totals]
    out += notes
    text = "\n".join(out)

    # markdown
    machine = machine_facts("pymunk", "numpy", "pettingzoo")
    systems = "; ".join(f"`{r.config.key}`: `{r.config.env_code}` with {_md_code(r.config.actions)}" for r in runners)
    method = (
        f"{args.steps:,} env steps in all ({per_config:,} per configuration) after {args.warmup:,} warm-up steps "
        f"each, in {args.chunks} chunks; within a chunk the configurations alternate blocks of at most "
        f"{args.block:,} steps (order rotated every block). The timed loop is the whole loop: actions, `env.step`, "
        "hashing every step's observations and rewards, `env.reset()` at every episode end. Steps/s of a "
        "configuration in a chunk: its steps over the process CPU time (`time.process_time`) and over the wall time "
        "of its blocks. Memory at every chunk's end after `gc.collect()`: RSS (`/proc/self/statm`), "
        "`sys.getallocatedblocks()`, `len(gc.get_objects())`. Heap pass (untimed, after the soak): "
        f"{args.heap_chunks} chunks of {args.heap_steps // args.heap_chunks:,} more steps per configuration with "
        "`tracemalloc` on; growth of the traced memory from the end of its first chunk to its end. Determinism: "
        f"a fresh env replays the first and last {args.replay} episodes of each configuration"
        + (" and the whole run" if args.replay_all else "")
        + "; then episodes from `reset(seed=s)`, s ∈ {" + ", ".join(map(str, CHECK_SEEDS)) + "}, in the soaked and "
        "in a fresh env (and policy) are compared bit for bit (observations, rewards, terminations, truncations, "
        "infos). Python's allocator and numpy keep caches and free lists that fill over the first episodes, so "
        "the block and object counts are judged on the second half of the run. The checksums identify the "
        "trajectories of this code with these library versions: a re-run gives the same."
    )
    md = [
        *section_head("soak", "Soak run (`benchmarks/soak.py`)", machine),
        "",
        f"Systems: {systems}. Each episode ends by truncation, contact or leaving the arena and is followed by "
        "`env.reset()` (the env's seeded stream after one `reset(seed=…)`).",
        "",
        f"Method: {method}",
        "",
        "| chunk | env steps | " + " | ".join(f"{key} steps/s (CPU) | {key} steps/s (wall) | {key} episodes"
                                             for key in keys) + " | RSS MiB | allocator blocks | gc objects |",
        "|---:|---:|" + "---:|---:|---:|" * len(keys) + "---:|---:|---:|",
    ]
    for row in rows:
        cells = [f"{row['chunk']}", f"{row['steps']:,}"]
        for key in keys:
            cells += [f"{row[key]['cpu']:,.0f}", f"{row[key]['wall']:,.0f}", f"{row[key]['episodes']:,}"]
        cells += [f"{row['rss'] / MiB:.1f}", f"{row['blocks']:,}", f"{row['objects']:,}"]
        md.append("| " + " | ".join(cells) + " |")
    md += ["", "| check | value | target | result |", "|---|---:|---:|---|"]
    md += [f"| {d} | {v} | {t} | {ok} |" for d, v, t, ok in ratios]
    md += [""]
    md += [f"- {key}: {steps:,} steps, {ended:,} episodes ended ({term:,} by contact or leaving the arena), "
           f"whole-run checksum `{cs}`" for key, steps, ended, term, cs in totals]
    md += [f"- {n}" for n in notes]
    if plot_name:
        md += ["", f"![steps/s and RSS against env steps]({plot_name})"]
    md += ["", *section_foot("soak", command)]
    return text, "\n".join(md) + "\n"


def _md_code(text: str) -> str:
    return f"`{text}`" if "(" in text else text


def _ranges(indices: list[int]) -> str:
    """``[0, 1, 2, 7, 8]`` as ``"0–2, 7–8"``."""
    spans: list[list[int]] = []
    for i in indices:
        if spans and i == spans[-1][1] + 1:
            spans[-1][1] = i
        else:
            spans.append([i, i])
    return ", ".join(f"{a}–{b}" if b > a else f"{a}" for a, b in spans)


# --- main -------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--steps", type=int, default=None, help="env steps in all, split evenly between the "
                   "configurations (default 1000000; quick: 40000)")
    p.add_argument("--chunks", type=int, default=None, help="chunks (default 20; quick: 4)")
    p.add_argument("--block", type=int, default=None, help="steps per block (default 5000; quick: 2500)")
    p.add_argument("--warmup", type=int, default=None, help="untimed steps per configuration first "
                   "(default 5000; quick: 500)")
    p.add_argument("--heap-steps", type=int, default=None, help="steps per configuration of the tracemalloc "
                   "pass (default 20000; quick: 3000)")
    p.add_argument("--heap-chunks", type=int, default=None, help="chunks of the tracemalloc pass (default 4; quick: 3)")
    p.add_argument("--replay", type=int, default=10, help="first and last episodes a fresh env replays (default 10)")
    p.add_argument("--replay-all", action="store_true", help="replay the whole run in a fresh env too "
                   "(default with --quick)")
    p.add_argument("--plot", type=Path, default=None, help=f"write the plot here (default {PLOT.name} next to "
                   f"{RESULTS.name} when it is written)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--quick", action="store_true", help="smoke run: short, does not write RESULTS.md")
    p.add_argument("--no-write", action="store_true", help=f"do not update {RESULTS.name} or write the plot")
    args = p.parse_args(argv)
    defaults = {"steps": (1_000_000, 40_000), "chunks": (20, 4), "block": (5_000, 2_500), "warmup": (5_000, 500),
                "heap_steps": (20_000, 3_000), "heap_chunks": (4, 3)}
    for name, (full, quick) in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, quick if args.quick else full)
    args.replay_all = args.replay_all or args.quick
    if args.chunks < 2 or args.heap_chunks < 2:
        p.error("--chunks and --heap-chunks must be ≥ 2")
    if args.steps < len(CONFIGS) * args.chunks or args.block < 1 or args.warmup < 0 or args.replay < 1:
        p.error("--steps must give every configuration a step per chunk; --block and --replay ≥ 1, --warmup ≥ 0")
    if args.heap_steps < args.heap_chunks:
        p.error("--heap-steps must be ≥ --heap-chunks")
    write = not (args.quick or args.no_write)
    plot_path = args.plot if args.plot is not None else (PLOT if write else None)

    loads = [os.getloadavg()[0]]
    t_start = time.perf_counter()
    runners = [Runner(c, keep=args.replay) for c in CONFIGS]
    for r in runners:
        r.run(args.warmup)
    per_chunk = args.steps // len(runners) // args.chunks
    args.steps = per_chunk * args.chunks * len(runners)
    t_soak = time.perf_counter()
    rows = soak(runners, args.chunks, per_chunk, args.block, progress=not args.no_progress)
    t_heap = time.perf_counter()
    heap = heap_pass(runners, args.heap_chunks, args.heap_steps // args.heap_chunks)
    t_checks = time.perf_counter()

    checks: dict[str, dict] = {}
    for r in runners:
        checks[r.config.key] = {"checksum": r.checksum(), "steps": r.steps}
    for r in runners:
        c = checks[r.config.key]
        if args.replay_all:
            c["whole"] = replay_all(r, c["steps"], c["checksum"])
        c["edges"] = replay_edges(r)
        c["fresh"] = compare_fresh(r)
    t_end = time.perf_counter()
    elapsed = {"all": t_end - t_start, "soak": t_heap - t_soak, "heap": t_checks - t_heap, "checks": t_end - t_checks}
    loads.append(os.getloadavg()[0])

    if plot_path is not None:
        plot(rows, [r.config.key for r in runners], plot_path)
    plot_name = None
    if plot_path is not None and plot_path.resolve().parent == RESULTS.parent:
        plot_name = plot_path.name
    command = " ".join(["python benchmarks/soak.py", *map(shlex.quote, argv)])
    text, section = build_report(args, runners, rows, heap, checks, elapsed, loads, plot_name, command)
    print(text)
    if plot_path is not None:
        print(f"wrote {plot_path}")
    if write:
        write_section("soak", section)
        print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
