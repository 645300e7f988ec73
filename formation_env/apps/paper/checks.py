"""Checks of the paper's claims: the analytic equilibrium of follower 1, the table's rows, checks (a)-(d)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from baselines.nf_policy import NFOptions, follower_geometry
from formation_env.apps.paper.runs import (
    EQUILIBRIUM_TOL,
    FUNCTION_NAMES,
    PAPER_LEADER_RADIUS,
    PAPER_LEADER_SPEED,
    PARENT_REST_TOL,
    SETTLE_TOL,
    STEADY_WINDOW,
    STOPPED_ERROR_TOL,
    V_RISE_TOL,
    PaperRun,
    paper_robot,
)
from formation_env.formation import preset


# --- the analytic equilibrium of follower 1 ------------------------------------------------
@dataclass(frozen=True)
class Equilibrium:
    """Follower 1's LFS equilibrium on the chart (``l`` m, ``ψ`` rad) and its distance from
    the desired point (m); ``residuals`` of the two equations at the solution."""

    l: float
    psi: float
    l_des: float
    psi_des: float
    error: float
    residuals: tuple[float, float]
    iterations: int


def equilibrium_residuals(
    l: float,
    psi: float,
    l_des: float,
    psi_des: float,
    a1: float,
    v0: float,
    omega0: float,
    k1: float = 3.0,
    k2: float = 3.0,
    ka: float = 0.05,
) -> tuple[float, float]:
    """``(k1 l̃ (1 + ka/(l − a1)) + v0 cos ψ,  k2 ψ̃ − v0 sin ψ / l + ω0)``: zero at the equilibrium."""
    r1 = k1 * (l - l_des) * (1.0 + ka / (l - a1)) + v0 * math.cos(psi)
    r2 = k2 * (psi - psi_des) - v0 * math.sin(psi) / l + omega0
    return r1, r2


def lfs_equilibrium(
    l_des: float,
    psi_des: float,
    a1: float,
    v0: float,
    omega0: float,
    k1: float = 3.0,
    k2: float = 3.0,
    ka: float = 0.05,
    tol: float = 1e-14,
    max_iter: int = 50,
) -> Equilibrium:
    """Solve ``k1 l̃ (1 + ka/(l − a1)) = −v0 cos ψ`` and ``k2 ψ̃ = v0 sin ψ / l − ω0`` for the chart
    position ``(l, ψ)`` of follower 1 (one parent, the leader moving at ``(v0, ω0)`` m/s, rad/s)
    by Newton's method from ``(l_des, ψ_des)``, with ``l̃ = l − l_des``, ``ψ̃ = ψ − ψ_des``.

    The steady formation error is the distance between the points at ``(l, ψ)`` and
    ``(l_des, ψ_des)``: ``sqrt(l² + l_des² − 2 l l_des cos ψ̃)`` (m). Raises ``ValueError``
    if the iteration does not converge or leaves the barrier's domain ``l > a1``.
    """
    l, psi = float(l_des), float(psi_des)
    iterations = 0
    while True:
        if iterations == max_iter:
            raise ValueError(f"the equilibrium did not converge in {max_iter} iterations")
        iterations += 1
        r1, r2 = equilibrium_residuals(l, psi, l_des, psi_des, a1, v0, omega0, k1, k2, ka)
        g = l - a1
        j11 = k1 * ((1.0 + ka / g) - (l - l_des) * ka / (g * g))
        j12 = -v0 * math.sin(psi)
        j21 = v0 * math.sin(psi) / (l * l)
        j22 = k2 - v0 * math.cos(psi) / l
        det = j11 * j22 - j12 * j21
        if det == 0.0 or not math.isfinite(det):
            raise ValueError("the equilibrium equations are singular at the current iterate")
        dl = (j22 * r1 - j12 * r2) / det
        dpsi = (-j21 * r1 + j11 * r2) / det
        l, psi = l - dl, psi - dpsi
        if not l > a1:
            raise ValueError(f"the Newton iteration left the barrier's domain (l = {l:.6g} m ≤ a1 = {a1:.6g} m)")
        if abs(dl) < tol and abs(dpsi) < tol:
            break
    residuals = equilibrium_residuals(l, psi, l_des, psi_des, a1, v0, omega0, k1, k2, ka)
    error = math.sqrt(max(0.0, l * l + l_des * l_des - 2.0 * l * l_des * math.cos(psi - psi_des)))
    return Equilibrium(l, psi, l_des, psi_des, error, residuals, iterations)


def paper_equilibrium() -> Equilibrium:
    """Follower 1's equilibrium for the paper's numbers, constants taken from the controller."""

    options = NFOptions()
    geometry = follower_geometry(preset("triangle"), 1, paper_robot(), options)
    g = options.gains
    omega0 = PAPER_LEADER_SPEED / PAPER_LEADER_RADIUS
    return lfs_equilibrium(geometry.l_des, geometry.psi_des, geometry.a, PAPER_LEADER_SPEED, omega0, g.k1, g.k2, g.ka)


# --- table rows and checks -----------------------------------------------------------------
@dataclass(frozen=True)
class Row:
    """One line of the table: one follower in one run (lengths in m)."""

    scenario: str
    start: str
    leader: str
    dynamics: str
    follower: str
    final_error: float
    peak_error: float
    steady_error: float
    settle_range: float
    min_distance: float
    switches: int
    functions: str
    max_V_rise: float


COLUMNS = (
    ("scenario", "scenario"),
    ("start", "start"),
    ("leader", "leader"),
    ("dynamics", "dynamics"),
    ("follower", "follower"),
    ("final_error", "final error (m)"),
    ("peak_error", "peak error (m)"),
    ("steady_error", "steady error, last 20 s mean (m)"),
    ("settle_range", "last 20 s range (m)"),
    ("min_distance", "min centre distance (m)"),
    ("switches", "switches"),
    ("functions", "functions used"),
    ("max_V_rise", "max V rise between steps"),
)


def rows_of(run: PaperRun) -> list[Row]:
    """The table rows of ``run``, one per follower."""
    out = []
    for k, agent in enumerate(run.agents, start=1):
        e = run.error[:, k - 1]
        out.append(
            Row(
                scenario=run.scenario.name,
                start=run.scenario.init,
                leader=run.scenario.leader,
                dynamics=run.dynamics,
                follower=agent,
                final_error=float(e[-1]),
                peak_error=float(e.max()),
                steady_error=run.steady_error(k),
                settle_range=run.settle_range(k),
                min_distance=float(run.min_distance[:, k - 1].min()),
                switches=int(run.switches[-1, k - 1]),
                functions="+".join(FUNCTION_NAMES.get(n, n) for n in run.functions_used(k)),
                max_V_rise=run.max_V_rise(k),
            )
        )
    return out


@dataclass(frozen=True)
class Check:
    """One check of §10: ``status`` is ``"PASS"``, ``"FAIL"`` or ``"SKIP"``."""

    label: str  #: "a", "b", "c" or "d"
    name: str
    status: str
    measured: str
    criterion: str

    @property
    def passed(self) -> bool:
        return self.status == "PASS"

    def line(self) -> str:
        return f"{self.status:4s}  ({self.label}) {self.name}: {self.measured}  [{self.criterion}]"


def _status(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def _skip(label: str, name: str, criterion: str) -> Check:
    return Check(label, name, "SKIP", "not run", criterion)


def check_leader_stopped(runs: dict[tuple[str, str], PaperRun]) -> list[Check]:
    """(a): kinematic leader-stopped runs: final errors < 1e-6 m; V never rises except at switches."""
    checks = []
    for name in ("outside_stop", "inside_stop"):
        run = runs.get((name, "kinematic"))
        crit_e = f"every follower's final error < {STOPPED_ERROR_TOL:g} m"
        crit_v = (
            f"active V rises by ≤ {V_RISE_TOL:g} between steps in which the follower's parents are at "
            f"rest (moved < {PARENT_REST_TOL:g} m), except at a switch"
        )
        if run is None:
            checks += [
                _skip("a", f"{name}, kinematic: error → 0", crit_e),
                _skip("a", f"{name}, kinematic: V never rises", crit_v),
            ]
            continue
        finals = [float(run.error[-1, k]) for k in range(len(run.agents))]
        rises = [run.max_V_rise(k) for k in range(1, len(run.agents) + 1)]
        checks.append(
            Check(
                "a",
                f"{name}, kinematic: error → 0",
                _status(all(e < STOPPED_ERROR_TOL for e in finals)),
                ", ".join(f"{a} {e:.3g} m" for a, e in zip(run.agents, finals)),
                crit_e,
            )
        )
        checks.append(
            Check(
                "a",
                f"{name}, kinematic: V never rises",
                _status(all(r <= V_RISE_TOL for r in rises)),
                ", ".join(f"{a} max rise {r:.3g}" for a, r in zip(run.agents, rises)),
                crit_v,
            )
        )
    return checks


def check_equilibrium(runs: dict[tuple[str, str], PaperRun], equilibrium: Equilibrium) -> list[Check]:
    """(b): follower 1's steady error in every circle run equals the analytic equilibrium's."""
    checks = []
    crit = f"|steady − analytic {equilibrium.error:.5f} m| < {EQUILIBRIUM_TOL:g} m"
    for (name, dynamics), run in runs.items():
        if run.scenario.leader != "circle":
            continue
        steady = run.steady_error(1)
        diff = abs(steady - equilibrium.error)
        checks.append(
            Check(
                "b",
                f"{name}, {dynamics}: follower_1 steady error",
                _status(diff < EQUILIBRIUM_TOL),
                f"{steady:.5f} m (off by {diff:.2g} m)",
                crit,
            )
        )
    if not checks:
        checks.append(_skip("b", "leader on the circle: follower_1 steady error", crit))
    return checks


def check_no_collision(runs: dict[tuple[str, str], PaperRun]) -> list[Check]:
    """(c): every centre distance above ``2h`` in every run."""
    checks = []
    for (name, dynamics), run in runs.items():
        two_h = 2.0 * run.body_radius
        closest = float(run.min_distance.min())
        checks.append(
            Check(
                "c",
                f"{name}, {dynamics}: no collision",
                _status(closest > two_h),
                f"min centre distance {closest:.4f} m",
                f"> 2h = {two_h:g} m",
            )
        )
    return checks


def check_settled(runs: dict[tuple[str, str], PaperRun]) -> list[Check]:
    """(d): every follower's error varies by less than 1e-3 m over the last 20 s of every run."""
    checks = []
    for (name, dynamics), run in runs.items():
        ranges = [run.settle_range(k) for k in range(1, len(run.agents) + 1)]
        checks.append(
            Check(
                "d",
                f"{name}, {dynamics}: error settles",
                _status(max(ranges) < SETTLE_TOL),
                ", ".join(f"{a} range {r:.2g} m" for a, r in zip(run.agents, ranges)),
                f"last {STEADY_WINDOW:g} s vary by < {SETTLE_TOL:g} m",
            )
        )
    return checks


def evaluate_checks(runs: dict[tuple[str, str], PaperRun], equilibrium: Equilibrium | None = None) -> list[Check]:
    """All checks (a)–(d) on ``runs`` (keyed by ``(scenario name, dynamics)``)."""
    equilibrium = paper_equilibrium() if equilibrium is None else equilibrium
    return (
        check_leader_stopped(runs)
        + check_equilibrium(runs, equilibrium)
        + check_no_collision(runs)
        + check_settled(runs)
    )
