"""One recipe for "an env to build and run": every application and training task uses it.

A :class:`Recipe` names everything ``leader_follower_v0.parallel_env`` needs — the
formation, the leader program, the start, the world, the robot, the episode length,
noise, latency, the reward weights and whether contact ends the episode — and is
checked when it is made, with a ``ValueError`` naming the field and what is allowed.
``recipe.make_env(**overrides)`` builds one env; ``recipe.replace(...)`` a variant.
Programs and starts that keep state between resets are built fresh for every env
(a :class:`~formation_env.leaders.LeaderChoice` or a :class:`PerEnv` factory), so two
envs of one recipe never share one. Units: metres, seconds, radians.

The compare suite's cells, the paper's runs, the laws' scenarios and the training tasks
are recipes (``formation_env.apps`` and ``baselines.rl.tasks``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from formation_env import leader_follower_v0
from formation_env.formation import PRESETS, FormationSpec, preset
from formation_env.leaders import LEADERS, LeaderChoice
from formation_env.observation import SHAPE_MODES
from formation_env.robot import RobotParams
from formation_env.starts import INITS, InitFn, check_init_name
from formation_env.validation import integer, number
from formation_env.worlds import WORLDS


@dataclass(frozen=True)
class PerEnv:
    """Something stateful built fresh for every env: ``factory(formation)`` returns the leader
    program or the ``init`` callable of one env (e.g. a mixture that remembers its last draw)."""

    factory: Callable[[FormationSpec], Any]
    label: str = "custom"

    def __post_init__(self) -> None:
        if not callable(self.factory):
            raise ValueError(f"PerEnv factory must be callable f(formation), got {self.factory!r}")


@dataclass(frozen=True)
class Recipe:
    """An env to build and run (see the module docstring); defaults are the env's.

    ``formation`` a preset name of :data:`~formation_env.formation.PRESETS` or a
    :class:`FormationSpec`; ``leader`` a program name of :data:`~formation_env.leaders.LEADERS`,
    a :class:`LeaderChoice` or a :class:`PerEnv`; ``init`` a start name of
    :data:`~formation_env.starts.INITS`, an ``init`` callable ``f(rng, formation, robot)`` or a
    :class:`PerEnv`; ``world`` a name of :data:`~formation_env.worlds.WORLDS`; ``dt`` (s),
    ``arena`` (m), ``pose_noise`` (m), ``heading_noise`` (rad), ``latency`` (steps);
    ``error_scale`` (m), ``effort_weight`` and ``collision_penalty`` are the reward weights.
    """

    formation: str | FormationSpec = "triangle"
    leader: str | LeaderChoice | PerEnv = "circle"
    init: str | InitFn | PerEnv = "formation"
    world: str = "pymunk"
    robot: RobotParams = field(default_factory=RobotParams)
    max_cycles: int = 1200
    dt: float = 0.05
    physics_substeps: int = 5
    arena: float | None = 8.0
    walls: bool = False
    pose_noise: float = 0.0
    heading_noise: float = 0.0
    latency: int = 0
    error_scale: float = 0.1
    effort_weight: float = 0.01
    collision_penalty: float = 10.0
    terminate_on_collision: bool = True
    #: the K nearest other robots in every observation (``leader_follower_v1``'s block); 0: v0's layout
    neighbours: int = 0
    #: ``"parent"`` (v0's goals, the paper's) or ``"leader"`` (slots in the leader's frame, through the
    #: relayed leader frame block of ``leader_follower_v1``); ``relay_latency`` steps per hop
    shape: str = "parent"
    relay_latency: int = 1

    def __post_init__(self) -> None:
        if isinstance(self.formation, str):
            PRESETS.entry(self.formation)  # ValueError listing the presets
        elif not isinstance(self.formation, FormationSpec):
            raise ValueError(f"recipe formation must be one of {PRESETS.names()} or a FormationSpec, "
                             f"got {self.formation!r}")
        if isinstance(self.leader, str):
            LEADERS.entry(self.leader)
        elif not isinstance(self.leader, (LeaderChoice, PerEnv)):
            raise ValueError(f"recipe leader must be one of {LEADERS.names()}, a LeaderChoice or a PerEnv, "
                             f"got {self.leader!r}")
        if isinstance(self.init, str):
            check_init_name(self.init, self.spec())
        elif not callable(self.init) and not isinstance(self.init, PerEnv):
            raise ValueError(f"recipe init must be one of {INITS.names()}, a callable or a PerEnv, got {self.init!r}")
        WORLDS.entry(self.world)
        if not isinstance(self.robot, RobotParams):
            raise ValueError(f"recipe robot must be a RobotParams, got {self.robot!r}")
        integer("recipe max_cycles", self.max_cycles, minimum=1)
        integer("recipe physics_substeps", self.physics_substeps, minimum=1)
        integer("recipe latency", self.latency, minimum=0)
        integer("recipe neighbours", self.neighbours, minimum=0)
        integer("recipe relay_latency", self.relay_latency, minimum=0)
        if not isinstance(self.shape, str) or self.shape not in SHAPE_MODES:
            raise ValueError(f"recipe shape must be one of {list(SHAPE_MODES)}, got {self.shape!r}")
        number("recipe dt", self.dt, positive=True, unit=" s")
        if self.arena is not None:
            number("recipe arena", self.arena, positive=True, unit=" m")
        for name in ("pose_noise", "heading_noise", "effort_weight", "collision_penalty"):
            number(f"recipe {name}", getattr(self, name), minimum=0.0)
        number("recipe error_scale", self.error_scale, positive=True, unit=" m")
        for name in ("walls", "terminate_on_collision"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"recipe {name} must be True or False, got {getattr(self, name)!r}")

    # --- building ------------------------------------------------------------------------------
    def spec(self) -> FormationSpec:
        """The formation as a :class:`FormationSpec`."""
        return preset(self.formation) if isinstance(self.formation, str) else self.formation

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``leader_follower_v0.parallel_env`` (fresh stateful parts every call)."""
        formation = self.spec()
        return {
            "formation": formation if isinstance(self.formation, FormationSpec) else self.formation,
            "leader": self._leader(formation),
            "init": self.init.factory(formation) if isinstance(self.init, PerEnv) else self.init,
            "robot": self.robot,
            "dynamics": self.world,
            "max_cycles": self.max_cycles,
            "dt": self.dt,
            "physics_substeps": self.physics_substeps,
            "arena": self.arena,
            "walls": self.walls,
            "pose_noise": self.pose_noise,
            "heading_noise": self.heading_noise,
            "latency": self.latency,
            "error_scale": self.error_scale,
            "effort_weight": self.effort_weight,
            "collision_penalty": self.collision_penalty,
            "terminate_on_collision": self.terminate_on_collision,
            # only when asked for, so that recipes of v0's layout give the very keywords they always gave
            **({"neighbours": self.neighbours} if self.neighbours else {}),
            **({"shape": self.shape, "relay_latency": self.relay_latency} if self.shape != "parent" else {}),
        }

    def _leader(self, formation: FormationSpec) -> Any:
        if isinstance(self.leader, LeaderChoice):
            return self.leader.build()
        if isinstance(self.leader, PerEnv):
            return self.leader.factory(formation)
        return self.leader

    def make_env(self, **overrides: Any) -> Any:
        """One ``leader_follower_v0`` parallel env of this recipe; ``overrides`` go to the env."""
        return leader_follower_v0.parallel_env(**{**self.env_kwargs(), **overrides})

    def replace(self, **changes: Any) -> Recipe:
        """A copy with ``changes`` (checked like a new recipe)."""
        return dataclasses.replace(self, **changes)

    @property
    def label(self) -> str:
        """A short human description: formation, leader, start, world."""
        formation = self.formation if isinstance(self.formation, str) else (self.formation.name or "custom")
        leader = self.leader if isinstance(self.leader, str) else self.leader.label
        init = self.init if isinstance(self.init, str) else getattr(self.init, "label", "custom")
        return f"{formation}, leader {leader}, start {init}, {self.world}"
