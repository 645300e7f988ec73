"""formation-env: leader–follower formation driving of differential-drive robots.

A PettingZoo environment (:mod:`formation_env.leader_follower_v0`; ``leader_follower_v1``
adds the nearest neighbours to the observation) of Pololu-3pi
sized unicycle robots simulated in pymunk, with the navigation-function
controller and conventional laws as baselines (package ``baselines``).
Units are SI throughout: metres, seconds, radians.
"""

from formation_env import leader_follower_v0, leader_follower_v1
from formation_env.formation import PRESETS, FollowerSpec, FormationSpec, preset
from formation_env.leaders import LeaderProgram
from formation_env.robot import RobotParams

__version__ = "0.1.0"

__all__ = [
    "PRESETS",
    "FollowerSpec",
    "FormationSpec",
    "LeaderProgram",
    "RobotParams",
    "leader_follower_v0",
    "leader_follower_v1",
    "preset",
    "__version__",
]
