"""Leader programs: the bounded input ``u0(t) = (v0, ω0)`` that drives the leader.

The leader is not an agent. Its input is the disturbance of the followers'
Leader-to-Formation Stability (LFS) problem: followers do not observe it. Every
program declares bounds ``|v0| ≤ v_bound`` (m/s) and ``|ω0| ≤ omega_bound``
(rad/s); the environment checks them against the robot's limits and raises if a
program ever breaks them.

=============== ===================================================================
name            input
=============== ===================================================================
``stop``        ``(0, 0)``
``straight``    ``(v, 0)``
``circle``      ``(v, v / radius)``
``figure8``     a lap of a circle to the left, then a lap to the right, repeated
``stop_and_go`` ``circle`` for ``go`` s, then stopped for ``stop`` s, repeated
``random``      smooth sums of sinusoids with random phases and frequencies
                (seeded by the env); bounded by construction
``waypoints``   pure pursuit through a list of points at speed ``v``
``arc``         ``(v, ω)`` held: a circle of radius ``|v/ω|``, either direction
callable        ``f(t) -> (v0, ω0)`` (wrap it in :class:`FromCallable` to declare bounds)
``external``    set each step with ``env.unwrapped.set_leader_input(v0, ω0)`` (a gamepad)
=============== ===================================================================

Times in seconds, speeds in m/s, turn rates in rad/s, lengths in metres.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formation_env.geometry import wrap_angles
from formation_env.registry import Registry
from formation_env.validation import integer, number


class LeaderProgram:
    """Base class. Subclasses set ``v_bound`` and ``omega_bound`` and implement ``__call__``."""

    name: str = "program"
    v_bound: float = 0.0
    omega_bound: float = 0.0

    def reset(self, rng: np.random.Generator) -> None:
        """Start again at ``t = 0``; random programs draw their parameters from ``rng``."""

    def __call__(self, t: float, pose: tuple[float, float, float]) -> tuple[float, float]:
        """Leader input at time ``t`` (s) given the leader's pose ``(x, y, θ)``."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(v_bound={self.v_bound:g}, omega_bound={self.omega_bound:g})"


def _positive(name: str, value: float) -> float:
    return number(name, value, positive=True)


def _non_negative(name: str, value: float) -> float:
    return number(name, value, minimum=0.0)


class Stop(LeaderProgram):
    name = "stop"

    def __call__(self, t, pose):
        return 0.0, 0.0


class Straight(LeaderProgram):
    name = "straight"

    def __init__(self, v: float = 0.1) -> None:
        self.v = self.v_bound = _non_negative("v", v)

    def __call__(self, t, pose):
        return self.v, 0.0


class Circle(LeaderProgram):
    """The paper's leader: a circle of ``radius`` (m) at speed ``v`` (m/s), to the left."""

    name = "circle"

    def __init__(self, v: float = 0.1, radius: float = 1.0) -> None:
        self.v = self.v_bound = _non_negative("v", v)
        self.radius = _positive("radius", radius)
        self.omega = self.omega_bound = self.v / self.radius

    def __call__(self, t, pose):
        return self.v, self.omega


class FigureEight(LeaderProgram):
    """Two tangent circles of ``radius``: one lap turning left, one lap turning right."""

    name = "figure8"

    def __init__(self, v: float = 0.1, radius: float = 0.75) -> None:
        self.v = self.v_bound = _positive("v", v)
        self.radius = _positive("radius", radius)
        self.omega_bound = self.v / self.radius
        self.lap = 2.0 * math.pi * self.radius / self.v

    def __call__(self, t, pose):
        left = int(t // self.lap) % 2 == 0
        return self.v, (self.omega_bound if left else -self.omega_bound)


class StopAndGo(LeaderProgram):
    """``Circle(v, radius)`` for ``go`` seconds, then stopped for ``stop`` seconds, repeated."""

    name = "stop_and_go"

    def __init__(self, v: float = 0.1, radius: float = 1.0, go: float = 8.0, stop: float = 4.0) -> None:
        self.v = self.v_bound = _positive("v", v)
        self.radius = _positive("radius", radius)
        self.go = _positive("go", go)
        self.stop = _positive("stop", stop)
        self.omega_bound = self.v / self.radius

    def __call__(self, t, pose):
        if t % (self.go + self.stop) < self.go:
            return self.v, self.omega_bound
        return 0.0, 0.0


class RandomSmooth(LeaderProgram):
    """Smooth random input: ``v0 = v_mean + v_amp Σ a_k sin(2π f_k t + φ_k)``, likewise ``ω0``.

    Weights ``a_k ≥ 0`` sum to one, so ``|v0 − v_mean| ≤ v_amp`` and ``|ω0| ≤ omega_amp``
    hold by construction. Frequencies are drawn in ``[f_min, f_max]`` Hz at reset.
    """

    name = "random"

    def __init__(
        self,
        v_mean: float = 0.1,
        v_amp: float = 0.06,
        omega_amp: float = 0.4,
        modes: int = 4,
        f_min: float = 0.005,
        f_max: float = 0.05,
    ) -> None:
        self.v_mean = _non_negative("v_mean", v_mean)
        self.v_amp = _non_negative("v_amp", v_amp)
        self.omega_amp = _non_negative("omega_amp", omega_amp)
        self.modes = integer("modes", modes, minimum=1)
        self.f_min = _positive("f_min", f_min)
        self.f_max = _positive("f_max", f_max)
        if self.f_max < self.f_min:
            raise ValueError(f"f_max ({f_max}) must be ≥ f_min ({f_min})")
        self.v_bound = self.v_mean + self.v_amp
        self.omega_bound = self.omega_amp
        self._terms: tuple[tuple[tuple[float, float, float], ...], ...] = ((), ())
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        terms = []
        for _ in range(2):
            w = rng.random(self.modes) + 0.1
            w /= w.sum()
            f = rng.uniform(self.f_min, self.f_max, self.modes)
            phase = rng.uniform(0.0, 2.0 * math.pi, self.modes)
            terms.append(tuple((float(a), 2.0 * math.pi * float(b), float(c)) for a, b, c in zip(w, f, phase)))
        self._terms = (terms[0], terms[1])

    def __call__(self, t, pose):
        tv, tw = self._terms
        sv = sum(a * math.sin(w * t + p) for a, w, p in tv)
        sw = sum(a * math.sin(w * t + p) for a, w, p in tw)
        return self.v_mean + self.v_amp * sv, self.omega_amp * sw


class Waypoints(LeaderProgram):
    """Pure pursuit through ``points`` (m) at speed ``v``; turn rate clipped to ``omega_max``.

    A waypoint counts as reached within ``tolerance`` (m). With ``loop`` the
    list repeats, otherwise the leader stops at the last point. A call passes at most one lap
    of waypoints: when every waypoint is within ``tolerance`` of the leader (one point with
    ``loop``, say) it holds still, ``(0, 0)``, until one is not.
    """

    name = "waypoints"

    def __init__(
        self,
        points: Sequence[tuple[float, float]] = ((1.5, 0.0), (1.5, 1.5), (0.0, 1.5), (0.0, 0.0)),
        v: float = 0.1,
        omega_max: float = 0.5,
        tolerance: float = 0.1,
        loop: bool = True,
    ) -> None:
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0 or not np.all(np.isfinite(pts)):
            raise ValueError("points must be a non-empty sequence of finite (x, y) pairs in metres")
        self.points = [tuple(map(float, p)) for p in pts]
        self.v = self.v_bound = _positive("v", v)
        self.omega_bound = _positive("omega_max", omega_max)
        self.tolerance = _positive("tolerance", tolerance)
        self.loop = bool(loop)
        self._target = 0

    def reset(self, rng):
        self._target = 0

    def __call__(self, t, pose):
        x, y, theta = pose
        for _ in range(len(self.points) + 1):  # at most one lap (a loop of reached points spun forever)
            if self._target >= len(self.points):
                return 0.0, 0.0
            tx, ty = self.points[self._target]
            if math.hypot(tx - x, ty - y) > self.tolerance:
                break
            self._target += 1
            if self.loop and self._target == len(self.points):
                self._target = 0
        else:  # every waypoint is reached: hold still
            return 0.0, 0.0
        alpha = math.remainder(math.atan2(ty - y, tx - x) - theta, 2.0 * math.pi)
        omega = 2.0 * self.v * math.sin(alpha) / max(math.hypot(tx - x, ty - y), self.tolerance)
        omega = min(self.omega_bound, max(-self.omega_bound, omega))
        return self.v, omega


class FromCallable(LeaderProgram):
    """A user function ``f(t) -> (v0, ω0)`` with declared bounds (m/s, rad/s)."""

    name = "callable"

    def __init__(self, fn: Callable[[float], tuple[float, float]], v_bound: float, omega_bound: float) -> None:
        if not callable(fn):
            raise ValueError(f"fn must be callable, got {fn!r}")
        self.fn = fn
        self.v_bound = _non_negative("v_bound", v_bound)
        self.omega_bound = _non_negative("omega_bound", omega_bound)

    def __call__(self, t, pose):
        out = self.fn(t)
        try:
            v, w = out
            return float(v), float(w)
        except (TypeError, ValueError):
            raise ValueError(
                f"leader callable {self.fn!r} must return two real numbers (v0, ω0), got {out!r}"
            ) from None


class External(LeaderProgram):
    """Input set from outside, e.g. by a person with a gamepad: :meth:`set_input`.

    The input holds until it is set again; it starts at ``(0, 0)`` on every reset.
    """

    name = "external"

    def __init__(self, v_bound: float = 0.3, omega_bound: float = 1.5) -> None:
        self.v_bound = _non_negative("v_bound", v_bound)
        self.omega_bound = _non_negative("omega_bound", omega_bound)
        self._u = (0.0, 0.0)

    def reset(self, rng):
        self._u = (0.0, 0.0)

    def set_input(self, v: float, omega: float) -> None:
        """Set ``u0 = (v, ω)`` (m/s, rad/s); raises ``ValueError`` if not finite or out of bounds."""
        v, omega = float(v), float(omega)
        if not (math.isfinite(v) and math.isfinite(omega)):
            raise ValueError(f"leader input must be finite, got ({v}, {omega})")
        if abs(v) > self.v_bound or abs(omega) > self.omega_bound:
            raise ValueError(
                f"leader input ({v}, {omega}) outside the bounds |v| ≤ {self.v_bound}, "
                f"|ω| ≤ {self.omega_bound}"
            )
        self._u = (v, omega)

    def __call__(self, t, pose):
        return self._u


class Arc(LeaderProgram):
    """Constant input ``(v, ω)`` (m/s, rad/s): a circle of radius ``|v/ω|``, either direction."""

    name = "arc"

    def __init__(self, v: float = 0.1, omega: float = -0.1) -> None:
        self.v, self.omega = number("v", v), number("omega", omega)
        self.v_bound, self.omega_bound = abs(self.v), abs(self.omega)

    def __call__(self, t, pose):
        return self.v, self.omega


class MixedLeader(LeaderProgram):
    """At every ``reset(rng)`` picks one of ``programs`` (with probabilities ``weights``) and
    resets it with ``rng``; then drives the leader with it. Its bounds are the largest of
    its members', so every member fits them. Not in :data:`LEADERS`: it needs its members."""

    name = "mixed"

    def __init__(self, programs: Sequence[LeaderProgram], weights: Sequence[float] | None = None) -> None:
        programs = list(programs)
        if not programs or not all(isinstance(p, LeaderProgram) for p in programs):
            raise ValueError("programs must be a non-empty sequence of LeaderProgram instances")
        self.programs = programs
        self.weights = probabilities(weights, len(programs), "weights")
        self.v_bound = max(p.v_bound for p in programs)
        self.omega_bound = max(p.omega_bound for p in programs)
        self.index = 0
        self.active: LeaderProgram = programs[0]

    def reset(self, rng: np.random.Generator) -> None:
        self.index = int(rng.choice(len(self.programs), p=self.weights))
        self.active = self.programs[self.index]
        self.active.reset(rng)

    def __call__(self, t, pose):
        return self.active(t, pose)

    def __repr__(self) -> str:
        return f"MixedLeader({len(self.programs)} programs, v_bound={self.v_bound:g}, omega_bound={self.omega_bound:g})"


def probabilities(weights: Sequence[float] | None, n: int, name: str) -> np.ndarray:
    """``n`` probabilities from ``weights`` (uniform without), or ``ValueError`` naming ``name``."""
    if weights is None:
        return np.full(n, 1.0 / n)
    w = np.asarray(weights, dtype=float)
    if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"{name} must be {n} finite numbers ≥ 0 with a positive sum, got {weights!r}")
    return w / w.sum()


#: the leader programs by name (each a class whose defaults make a valid program); ``leader="name"``
#: in the env, ``--leader name`` on the command line and recipes read it
LEADERS: Registry[type[LeaderProgram]] = Registry("leader program")
for _cls in (Stop, Straight, Circle, FigureEight, StopAndGo, RandomSmooth, Waypoints, External, Arc):
    LEADERS.register(_cls.name, _cls, summary=((_cls.__doc__ or "").strip().splitlines() or [""])[0])
del _cls
#: the former name of :data:`LEADERS`
PROGRAMS = LEADERS


@dataclass(frozen=True)
class LeaderChoice:
    """A leader program named in :data:`LEADERS` with its constructor keywords and a label for
    tables: a configuration, not a new program. ``build()`` makes a fresh instance."""

    name: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    label: str = ""

    def __post_init__(self) -> None:
        LEADERS.entry(self.name)  # ValueError listing the known programs
        if not isinstance(self.kwargs, Mapping) or not all(isinstance(k, str) for k in self.kwargs):
            raise ValueError(f"leader {self.name!r}: kwargs must be a mapping of keyword names, got {self.kwargs!r}")
        object.__setattr__(self, "kwargs", dict(self.kwargs))
        if not self.label:
            object.__setattr__(self, "label", self.name)

    def build(self) -> LeaderProgram:
        """A fresh program (programs keep state between resets, so each env gets its own)."""
        try:
            return LEADERS[self.name](**self.kwargs)
        except TypeError as exc:
            raise ValueError(f"leader {self.name!r} does not take {dict(self.kwargs)!r}: {exc}") from None


def make_leader(leader: str | LeaderProgram | Callable, v_limit: float, omega_limit: float) -> LeaderProgram:
    """A leader program from a name, an instance or a callable, checked against robot limits."""
    if isinstance(leader, LeaderProgram):
        program = leader
    elif isinstance(leader, str):
        if leader not in LEADERS:
            raise ValueError(
                f"unknown leader program {leader!r}; choose one of {sorted(LEADERS)}, "
                "a LeaderProgram or a callable f(t) -> (v0, ω0)"
            )
        program = LEADERS[leader]()
    elif callable(leader):
        program = FromCallable(leader, v_limit, omega_limit)
    else:
        raise ValueError(f"leader must be a program name, a LeaderProgram or a callable, got {leader!r}")
    if program.v_bound > v_limit + 1e-12 or program.omega_bound > omega_limit + 1e-12:
        raise ValueError(
            f"leader program {program!r} exceeds the robot's limits |v| ≤ {v_limit}, |ω| ≤ {omega_limit}"
        )
    return program


# --- batched programs: one program, many envs (numpy arrays over the env axis) ----------

#: calls of a stepped ``random`` program (:meth:`BatchedLeader.__call__` with ``dt``) between two
#: computations of its phases from ``t`` (each angle-addition turn adds ~1e-16 of rounding)
RANDOM_REFRESH = 64


class BatchedLeader:
    """One leader program for ``num_envs`` envs, seeded per env: :meth:`reset` takes one
    generator per env (the one the single env would hand its program) and :meth:`__call__`
    returns ``(v0[N], ω0[N])`` (m/s, rad/s) at times ``t[N]`` (s) and leader poses ``pose[N, 3]``.

    Every program of this module runs in numpy, without a loop over envs: the closed forms
    (``stop``, ``straight``, ``circle``, ``arc``, ``figure8``, ``stop_and_go``), ``random`` (its
    weights, frequencies and phases gathered into ``(modes, 2, N)`` arrays), ``waypoints`` (each
    env's target index an array, the scalar program's lap of reached waypoints one array pass per
    waypoint), ``external`` (the inputs an ``(N, 2)`` array, :meth:`set_inputs`) and ``mixed``
    (one batched member per program, each evaluated on the envs that drew it). Opaque
    programs (callables, user subclasses) keep one copy per env and are called env by env.
    Each env keeps a copy of the program (:attr:`copies`) that draws its parameters at
    :meth:`reset` exactly as the single env's program does; the arrays are read from it.
    Called with the time step ``dt`` (the vector env's steps), ``random`` turns its terms'
    phases on by angle addition instead of taking their sines (:meth:`_random_stepped`).
    """

    def __init__(self, program: LeaderProgram, num_envs: int, copies: Sequence[LeaderProgram] | None = None) -> None:
        self.program = program
        self.num_envs = num_envs
        self.v_bound, self.omega_bound = program.v_bound, program.omega_bound
        self._kind = type(program) if type(program) in _VECTORISED else None
        #: each env's own copy of the program (drawn at reset as the single env's)
        self.copies: list[LeaderProgram] = (
            list(copies) if copies is not None else [copy.deepcopy(program) for _ in range(num_envs)]
        )
        self._amp = self._omega = self._phase = np.zeros((0, 2, num_envs))
        self._target = np.zeros(num_envs, dtype=np.intp)  # waypoints: each env's next waypoint
        self._input = np.zeros((num_envs, 2))  # external: each env's (v0, ω0)
        self._index = np.zeros(num_envs, dtype=np.intp)  # mixed: each env's program
        self._members: list[BatchedLeader] = []
        self._rows: list[tuple[int, np.ndarray, np.ndarray]] | None = None  # mixed: _member_rows
        if self._kind is MixedLeader:
            self._members = [
                BatchedLeader(member, num_envs, [c.programs[m] for c in self.copies])  # type: ignore[attr-defined]
                for m, member in enumerate(program.programs)  # type: ignore[attr-defined]
            ]
        if self._kind is Waypoints:
            self._points = np.array(program.points, dtype=float)  # type: ignore[attr-defined]
        #: :meth:`per_env`: each env's program (index into the mixture's members), not drawn
        self._fixed: np.ndarray | None = None
        # random, stepped (:meth:`__call__` with ``dt``): sin and cos of every term's phase at each
        # env's last time, that time, the turn (cos, sin)(2π f_k dt) and the calls since the refresh
        self._sin = self._cos = self._turn_cos = self._turn_sin = np.zeros((0, 2, num_envs))
        self._last_t = np.full(num_envs, np.nan)  # NaN: no phase kept (never called, or reset since)
        self._turn_dt: float | None = None
        self._carried = 0

    @classmethod
    def per_env(cls, programs: Sequence[LeaderProgram]) -> BatchedLeader:
        """One program per env, ``programs[i]`` driving env ``i``: a :class:`MixedLeader` of the
        distinct programs (by identity: envs handed the same object share one batched member) whose
        choice is fixed per env instead of drawn, so that env ``i``'s program draws at :meth:`reset`
        exactly what ``programs[i]`` draws in a single env (the mixture draws nothing itself)."""
        members: dict[int, int] = {}
        distinct: list[LeaderProgram] = []
        for program in programs:
            if id(program) not in members:
                members[id(program)] = len(distinct)
                distinct.append(program)
        batched = cls(MixedLeader(distinct), len(programs))
        batched._fixed = np.array([members[id(program)] for program in programs], dtype=np.intp)
        return batched

    def reset(self, envs: np.ndarray, rngs: Sequence[np.random.Generator]) -> None:
        """Start the programs of the envs ``envs`` (indices) again, drawing from ``rngs`` (one each)."""
        for i, rng in zip(envs, rngs):
            if self._fixed is None:
                self.copies[i].reset(rng)
            else:  # per_env: the env's own program, reset as the single env resets it
                mixture: MixedLeader = self.copies[i]  # type: ignore[assignment]
                mixture.index = int(self._fixed[i])
                mixture.active = mixture.programs[mixture.index]
                mixture.active.reset(rng)
        self._load(np.asarray(envs, dtype=np.intp))

    def _load(self, envs: np.ndarray) -> None:
        """Read the state the copies of the envs ``envs`` drew at their reset into the arrays."""
        copies = self.copies
        if not len(envs):
            return
        if self._kind is RandomSmooth:
            modes = self.program.modes  # type: ignore[attr-defined]
            if self._amp.shape[0] != modes:  # (modes, 2, N): each mode's terms contiguous
                shape = (modes, 2, self.num_envs)
                self._amp, self._omega, self._phase = np.zeros(shape), np.zeros(shape), np.zeros(shape)
            terms = np.array([copies[i]._terms for i in envs], dtype=float).reshape(len(envs), 2, modes, 3)
            terms = terms.transpose(3, 2, 1, 0)  # (a_k, 2π f_k, φ_k), mode, v|ω, env
            self._amp[..., envs], self._omega[..., envs], self._phase[..., envs] = terms
            self._last_t[envs] = np.nan  # new terms: their phases are computed from t at the next call
            if self._turn_dt is not None and self._turn_cos.shape == self._omega.shape:  # and their turns now
                delta = self._omega[..., envs] * self._turn_dt
                self._turn_cos[..., envs], self._turn_sin[..., envs] = np.cos(delta), np.sin(delta)
        elif self._kind is Waypoints:
            self._target[envs] = [copies[i]._target for i in envs]
        elif self._kind is External:
            self._input[envs] = [copies[i]._u for i in envs]
        elif self._kind is MixedLeader:
            self._index[envs] = [copies[i].index for i in envs]
            self._rows = None
            for m, member in enumerate(self._members):
                member._load(envs[self._index[envs] == m])

    def set_inputs(self, v: np.ndarray, omega: np.ndarray) -> None:
        """``external``: every env's input ``(v[i], ω[i])`` (m/s, rad/s) from now on; ``ValueError``
        naming the env (the message of :meth:`External.set_input`), nothing set, if one is refused."""
        for i in range(self.num_envs):  # check all before setting any
            try:
                External(self.program.v_bound, self.program.omega_bound).set_input(v[i], omega[i])
            except ValueError as err:
                raise ValueError(f"env {i}: {err}") from None
        for i, program in enumerate(self.copies):
            program.set_input(v[i], omega[i])  # type: ignore[attr-defined]
        self._input[:, 0], self._input[:, 1] = v, omega

    def __call__(self, t: np.ndarray, pose: np.ndarray, dt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(v0[N], ω0[N])`` at times ``t[N]`` (s) and leader poses ``pose[N, 3]``. ``dt`` (s): the
        caller steps time by ``dt`` from its last call (an env reset since then excepted): ``random``
        then turns its terms' phases on by angle addition (:meth:`_random_stepped`)."""
        if dt is not None and self._kind is RandomSmooth:
            return self._random_stepped(t, dt)
        return self._evaluate(t, pose, slice(None))

    def _random_stepped(self, t: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``random`` at times ``t`` that are the last call's plus ``dt``: each term's phase
        ``ψ = 2π f_k t + φ_k`` turned on by ``δ = 2π f_k dt``, ``sin(ψ + δ) = sin ψ cos δ + cos ψ sin δ``,
        ``cos(ψ + δ) = cos ψ cos δ − sin ψ sin δ``, no trigonometry of ``ψ``; every env whose time is
        not its last plus ``dt`` (within 1e-9 s: reset, or first called) and, every
        :data:`RANDOM_REFRESH` calls, every env has its phases computed from ``t`` again, so that the
        rounding each turn adds (~1e-16) stays below 1e-13. The reference is :meth:`_evaluate`."""
        p: RandomSmooth = self.program  # type: ignore[assignment]
        if self._turn_dt != dt or self._carried >= RANDOM_REFRESH or self._sin.shape != self._omega.shape:
            delta = self._omega * dt
            self._turn_cos, self._turn_sin = np.cos(delta), np.sin(delta)
            self._turn_dt = dt
            self._sin, self._cos = np.empty_like(self._omega), np.empty_like(self._omega)
            fresh = np.arange(self.num_envs)
            self._carried = 0
        else:
            stepped = np.abs(t - self._last_t - dt) <= 1e-9  # False for NaN: no phase kept
            fresh = np.flatnonzero(~stepped)
            s, c, tc, ts = self._sin, self._cos, self._turn_cos, self._turn_sin
            new_s = s * tc
            new_s += c * ts
            c *= tc
            c -= s * ts
            s[...] = new_s
            self._carried += 1
        if len(fresh):  # the phases from t: ψ = 2π f_k t + φ_k
            psi = np.multiply(self._omega[..., fresh], t[fresh])
            psi += self._phase[..., fresh]
            self._sin[..., fresh], self._cos[..., fresh] = np.sin(psi), np.cos(psi)
        self._last_t[...] = t
        terms = self._sin * self._amp
        total = terms[0].copy()  # Σ a_k sin ψ_k, summed in the scalar order
        for term in terms[1:]:
            total += term
        return p.v_mean + p.v_amp * total[0], p.omega_amp * total[1]

    def _evaluate(self, t: np.ndarray, pose: np.ndarray, envs: np.ndarray | slice) -> tuple[np.ndarray, np.ndarray]:
        """``(v0, ω0)`` of the envs ``envs`` (indices, or all) at their times ``t`` and poses ``pose``."""
        p, kind = self.program, self._kind
        zero = np.zeros_like(t)
        if kind is Stop:
            return zero, zero.copy()
        if kind is Straight:
            return zero + p.v, zero  # type: ignore[attr-defined]
        if kind is Circle or kind is Arc:
            return zero + p.v, zero + p.omega  # type: ignore[attr-defined]
        if kind is FigureEight:  # int(t // lap) % 2 == 0: left
            left = np.floor_divide(t, p.lap) % 2.0 == 0.0  # type: ignore[attr-defined]
            return zero + p.v, np.where(left, p.omega_bound, -p.omega_bound)  # type: ignore[attr-defined]
        if kind is StopAndGo:
            going = np.remainder(t, p.go + p.stop) < p.go  # type: ignore[attr-defined]
            return np.where(going, p.v, 0.0), np.where(going, p.omega_bound, 0.0)  # type: ignore[attr-defined]
        if kind is RandomSmooth:  # v_mean + v_amp Σ a_k sin(2π f_k t + φ_k), summed in the scalar order
            terms = np.multiply(self._omega[..., envs], t)  # (modes, 2, N)
            terms += self._phase[..., envs]
            np.sin(terms, out=terms)
            terms *= self._amp[..., envs]
            s = terms[0].copy()
            for term in terms[1:]:
                s += term
            return p.v_mean + p.v_amp * s[0], p.omega_amp * s[1]  # type: ignore[attr-defined]
        if kind is Waypoints:
            return self._waypoints(pose, envs)
        if kind is External:
            inputs = self._input[envs]
            return inputs[:, 0].copy(), inputs[:, 1].copy()
        if kind is MixedLeader:
            return self._mixed(t, pose, envs)
        copies = self.copies if isinstance(envs, slice) else [self.copies[i] for i in envs]
        out = np.array([prog(float(ti), tuple(map(float, q))) for prog, ti, q in zip(copies, t, pose)])
        return out[:, 0].copy(), out[:, 1].copy()

    def _mixed(self, t: np.ndarray, pose: np.ndarray, envs: np.ndarray | slice) -> tuple[np.ndarray, np.ndarray]:
        """:class:`MixedLeader`: each member program on the envs that drew it (for all envs, the
        members' rows are kept from one reset to the next: :meth:`_member_rows`)."""
        if isinstance(envs, slice) and envs == slice(None):
            parts = self._member_rows()
        else:
            index = self._index[envs]
            every = np.arange(self.num_envs)[envs]  # env numbers of the rows
            parts = [(m, rows, every[rows]) for m in range(len(self._members))
                     if len(rows := np.flatnonzero(index == m))]
        v, w = np.zeros_like(t), np.zeros_like(t)
        for m, rows, numbers in parts:
            v[rows], w[rows] = self._members[m]._evaluate(t[rows], pose[rows], numbers)
        return v, w

    def _member_rows(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """``(member, rows, env numbers)`` of every member that drives some env, all envs in order;
        computed after a reset changed the choice (:meth:`_load` clears it)."""
        if self._rows is None:
            self._rows = [(m, rows, rows) for m in range(len(self._members))
                          if len(rows := np.flatnonzero(self._index == m))]
        return self._rows

    def _waypoints(self, pose: np.ndarray, envs: np.ndarray | slice) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`Waypoints.__call__` of every env: at most one lap of reached waypoints per call
        (one array pass per waypoint), then pure pursuit of the target, or ``(0, 0)`` with no
        target left or every waypoint reached. Each env's target index is the program's state."""
        p: Waypoints = self.program  # type: ignore[assignment]
        points, count = self._points, len(self._points)
        x, y, theta = pose[:, 0], pose[:, 1], pose[:, 2]
        target = self._target[envs]
        searching = np.ones(len(x), dtype=bool)  # still passing reached waypoints
        hold = np.zeros(len(x), dtype=bool)  # (0, 0): no target left, or a whole lap reached
        for _ in range(count + 1):
            ended = searching & (target >= count)  # past the last point without loop
            hold |= ended
            searching &= ~ended
            goal = points[np.minimum(target, count - 1)]
            far = np.hypot(goal[:, 0] - x, goal[:, 1] - y) > p.tolerance
            searching &= ~far
            if not searching.any():
                break
            target[searching] += 1
            if p.loop:
                target[searching & (target == count)] = 0
        hold |= searching  # every waypoint within tolerance: hold still
        self._target[envs] = target
        goal = points[np.minimum(target, count - 1)]
        dx, dy = goal[:, 0] - x, goal[:, 1] - y
        alpha = wrap_angles(np.arctan2(dy, dx) - theta)  # math.remainder(·, 2π)
        omega = 2.0 * p.v * np.sin(alpha) / np.maximum(np.hypot(dx, dy), p.tolerance)
        omega = np.minimum(p.omega_bound, np.maximum(-p.omega_bound, omega))
        return np.where(hold, 0.0, p.v), np.where(hold, 0.0, omega)


_VECTORISED = (Stop, Straight, Circle, Arc, FigureEight, StopAndGo, RandomSmooth, Waypoints, External, MixedLeader)
