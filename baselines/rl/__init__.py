"""Reinforcement learning of follower policies with stable-baselines3 (extra ``rl``)."""
