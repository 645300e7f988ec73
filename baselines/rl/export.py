"""Export the deterministic actor of an SB3 PPO or SAC ``MlpPolicy`` to one ``.npz`` file.

The file holds plain arrays only (no pickle: ``np.load(path, allow_pickle=False)``
reads it) and everything needed to reproduce ``model.predict(obs,
deterministic=True)`` and to turn its output into robot commands:

====================== ==================================================================
key                    content
====================== ==================================================================
``format``             ``"formation_env.mlp_policy"``; ``format_version`` 1
``n_layers``           number of linear layers ``L`` (hidden layers + the output layer)
``W{i}``, ``b{i}``     weights ``(out, in)`` and biases of layer ``i`` (float32)
``activation``         of the hidden layers: ``tanh``, ``relu``, ``elu``, ``silu``
``output``             ``clip`` (PPO: the Gaussian's mean, clipped to ``[−1, 1]``) or
                       ``tanh`` (SAC: ``tanh`` of the mean)
``mean_clip``          SAC with gSDE clips the mean to ``±mean_clip`` first; ``inf`` if not
``obs_norm``           1 if observations are normalised: ``clip((o − obs_mean) /
                       sqrt(obs_var + obs_eps), ±obs_clip)`` (VecNormalize's statistics)
``history``            observations stacked per follower (:mod:`baselines.rl.history`)
``obs_size``           entries of one observation (16)
``action_low/high``    the robot's action bounds ``(v m/s, ω rad/s)``; a normalised output
                       ``a ∈ [−1, 1]`` is sent as ``low + (a + 1)/2 · (high − low)``
``algo``               ``ppo`` or ``sac``
``env_json``           JSON of the env settings (task) the policy was trained for
``meta_json``          JSON of anything else (versions, training config)
====================== ==================================================================

:class:`baselines.learned.NumpyMLPPolicy` loads it without torch, checking every array
(:mod:`baselines.policy_file`), and refuses an env whose formation is not the ``env_json``
``"formation"`` it records unless asked to allow it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from baselines.policy_file import FORMAT, mlp_arrays
from baselines.residual import FEATURE_SIZE, GateOptions, residual_file_arrays

FORMAT_VERSION = 1


def _activation_name(module: Any) -> str | None:
    from torch import nn

    names = {nn.Tanh: "tanh", nn.ReLU: "relu", nn.ELU: "elu", nn.SiLU: "silu"}
    for cls, name in names.items():
        if type(module) is cls:
            if name == "elu" and module.alpha != 1.0:
                raise ValueError(f"only ELU with alpha = 1 is supported, got {module.alpha}")
            return name
    return None


def _layers(modules: list[Any]) -> tuple[list[tuple[np.ndarray, np.ndarray]], str | None]:
    """Linear layers and the (single) activation between them, in order."""
    from torch import nn

    layers, activations = [], set()
    for m in modules:
        if isinstance(m, nn.Sequential):
            sub, act = _layers(list(m))
            layers += sub
            if act:
                activations.add(act)
        elif isinstance(m, nn.Linear):
            w = m.weight.detach().cpu().numpy().astype(np.float32)
            b = (m.bias.detach().cpu().numpy() if m.bias is not None else np.zeros(w.shape[0])).astype(np.float32)
            layers.append((w, b))
        elif isinstance(m, (nn.Identity, nn.Flatten)):
            continue
        else:
            name = _activation_name(m)
            if name is None:
                raise ValueError(f"cannot export a layer of type {type(m).__name__}")
            activations.add(name)
    if len(activations) > 1:
        raise ValueError(f"the hidden layers mix activations {sorted(activations)}")
    return layers, (activations.pop() if activations else None)


def actor_arrays(model: Any) -> dict[str, Any]:
    """The deterministic actor of a PPO or SAC model with an ``MlpPolicy``: layers, activation,
    output map (see the module docstring)."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from torch import nn

    policy = model.policy
    mean_clip = math.inf
    if isinstance(model, PPO):
        if not isinstance(policy.action_dist, DiagGaussianDistribution) or policy.squash_output:
            raise ValueError("only PPO with a diagonal Gaussian (no gSDE, no squashing) can be exported")
        if not isinstance(policy.pi_features_extractor, FlattenExtractor):
            raise ValueError("only the MlpPolicy's FlattenExtractor is supported")
        hidden, activation = _layers(list(policy.mlp_extractor.policy_net))
        head, _ = _layers([policy.action_net])
        algo, output = "ppo", "clip"
    elif isinstance(model, SAC):
        actor = policy.actor
        if not isinstance(actor.features_extractor, FlattenExtractor):
            raise ValueError("only the MlpPolicy's FlattenExtractor is supported")
        hidden, activation = _layers(list(actor.latent_pi))
        mu = actor.mu
        if isinstance(mu, nn.Sequential):  # gSDE: Linear then Hardtanh(±clip_mean)
            linear, clip = list(mu)
            mean_clip = float(clip.max_val)
            mu = linear
        head, _ = _layers([mu])
        algo, output = "sac", "tanh"
    else:
        raise ValueError(f"only PPO and SAC models can be exported, got {type(model).__name__}")
    return mlp_arrays(hidden + head, activation=activation or "tanh", output=output, mean_clip=mean_clip, algo=algo)



def normalisation_arrays(vec_normalize: Any) -> dict[str, np.ndarray]:
    """The observation normalisation of a ``VecNormalize`` (``None``: none) as policy-file arrays:
    ``obs_norm`` and, when on, the running mean, variance, epsilon and clip the numpy inference
    applies."""
    norm = vec_normalize is not None and getattr(vec_normalize, "norm_obs", False)
    arrays = {"obs_norm": np.int64(1 if norm else 0)}
    if norm:
        rms = vec_normalize.obs_rms
        arrays.update(obs_mean=np.asarray(rms.mean, dtype=np.float64), obs_var=np.asarray(rms.var, dtype=np.float64),
                      obs_eps=np.float64(vec_normalize.epsilon), obs_clip=np.float64(vec_normalize.clip_obs))
    return arrays

def export_policy(
    model: Any,
    path: str | Path,
    *,
    action_low: np.ndarray,
    action_high: np.ndarray,
    history: int = 1,
    obs_size: int = 16,
    vec_normalize: Any = None,
    env_settings: dict[str, Any] | None = None,
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Write the deterministic actor of ``model`` to ``path`` (``.npz``) and return the path.

    ``action_low/high``: the robot's action bounds (m/s, rad/s) the normalised actions map to;
    ``vec_normalize``: the ``VecNormalize`` the model was trained behind (its observation
    statistics are exported if it normalises observations); ``env_settings``: the task.
    """
    arrays = actor_arrays(model)
    n_in = arrays["W0"].shape[1]
    if n_in != history * obs_size:
        raise ValueError(f"the policy takes {n_in} inputs, not history × obs_size = {history} × {obs_size}")
    arrays.update(
        format=np.str_(FORMAT),
        format_version=np.int64(FORMAT_VERSION),
        history=np.int64(history),
        obs_size=np.int64(obs_size),
        action_low=np.asarray(action_low, dtype=np.float32),
        action_high=np.asarray(action_high, dtype=np.float32),
        env_json=np.str_(json.dumps(env_settings or {}, sort_keys=True, default=str)),
        meta_json=np.str_(json.dumps(metadata or {}, sort_keys=True, default=str)),
    )
    arrays.update(normalisation_arrays(vec_normalize))
    return write_policy_npz(arrays, path)


def export_residual(
    model: Any,
    path: str | Path,
    *,
    delta_max: Any,
    gate: Any = None,
    vec_normalize: Any = None,
    env_settings: dict[str, Any] | None = None,
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Write the residual policy of ``model`` (a PPO trained on
    :class:`baselines.rl.general.ResidualVecEnv`) to ``path``: its deterministic actor as the
    correction's MLP, ``delta_max`` (m/s, rad/s), the gate's constants (default
    :class:`baselines.residual.GateOptions`) and the default NF options
    (:func:`baselines.residual.residual_file_arrays`)."""
    arrays = actor_arrays(model)
    if arrays["W0"].shape[1] != FEATURE_SIZE:
        raise ValueError(f"the policy takes {arrays['W0'].shape[1]} inputs, not the {FEATURE_SIZE} residual features")
    arrays.update(
        env_json=np.str_(json.dumps(env_settings or {}, sort_keys=True, default=str)),
        meta_json=np.str_(json.dumps(metadata or {}, sort_keys=True, default=str)),
    )
    arrays.update(normalisation_arrays(vec_normalize))
    return write_policy_npz(residual_file_arrays(arrays, delta_max=delta_max, gate=gate or GateOptions()), path)


def write_policy_npz(arrays: dict[str, Any], path: str | Path) -> Path:
    """Write an exported policy's arrays to ``path`` (``.npz`` added if missing; no pickle)."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path
