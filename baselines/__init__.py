"""Policies that act on ``leader_follower_v0`` observations: ``policy(obs) -> actions``."""

from baselines.simple import RandomPolicy, ZeroPolicy

__all__ = ["RandomPolicy", "ZeroPolicy"]
