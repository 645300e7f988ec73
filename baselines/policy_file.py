"""Reading and checking an exported policy file (``.npz``, :mod:`baselines.rl.export`).

:func:`read_policy_arrays` reads the file without pickle; :func:`check_policy_arrays` checks
every array the format defines — its kind, shape and dtype, that it is finite, that the
layers chain (``W{i}`` is ``(out, in)``, ``b{i}`` exactly ``(out,)``, each layer's input the
previous one's output, the first taking ``history · obs_size`` entries, the last giving one
entry per action), that ``action_low ≤ action_high``, that integer metadata is stored as an
integer — and returns the values with their Python types. Anything wrong, from a file that is
not a zip archive to a NaN weight, raises :class:`PolicyFileError` (a ``ValueError``) naming
the file and the key. Numpy only.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "formation_env.mlp_policy"
#: the format of a residual policy file (:mod:`baselines.residual`): an MLP file's keys plus the gate's
RESIDUAL_FORMAT = "formation_env.residual_policy"
#: the residual feature layouts this reader knows, with their sizes (:func:`baselines.residual.features`)
RESIDUAL_FEATURES = {"residual_v1": 25, "residual_v2": 28}
#: the format versions this reader understands
FORMAT_VERSIONS = (1,)
#: the hidden-layer activations the reader can evaluate
ACTIVATIONS = ("tanh", "relu", "elu", "silu")
#: the output maps of ``predict(deterministic=True)``: PPO clips, SAC takes tanh
OUTPUTS = ("clip", "tanh")
#: number of actions: ``(v m/s, ω rad/s)``
ACTION_SIZE = 2
#: more linear layers than this is no exported MLP policy
MAX_LAYERS = 64


class PolicyFileError(ValueError):
    """A policy file that cannot be read or whose arrays are not a valid exported policy; the
    message names the file and the key. Catch it (or ``ValueError``) to report a bad file."""


def read_policy_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` at ``path``, read without pickle; :class:`PolicyFileError`
    naming the file if it is missing, not a zip archive, truncated, empty or holds pickled data."""
    path = Path(path)
    if not path.is_file():
        raise PolicyFileError(f"no policy file at {path}" + (" (a directory)" if path.is_dir() else ""))
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise PolicyFileError(f"{path} holds a single array, not an exported policy (.npz archive)")
        with data:
            return {k: data[k] for k in data.files}
    except PolicyFileError:
        raise
    except Exception as err:
        # numpy and zipfile raise many types for a damaged archive (BadZipFile, EOFError,
        # OSError, ValueError, zlib.error, ...): to the user they all mean a bad file
        raise PolicyFileError(
            f"{path} is not a readable exported policy (.npz without pickle): {type(err).__name__}: {err}"
        ) from err


class _Checker:
    """Reads keys of one file's arrays, each check raising :class:`PolicyFileError` naming both."""

    def __init__(self, arrays: dict[str, Any], source: str) -> None:
        self.arrays, self.source = arrays, source or "policy arrays"

    def fail(self, key: str, message: str) -> PolicyFileError:
        return PolicyFileError(f"{self.source}: key {key!r} {message}")

    def get(self, key: str, default: Any = None, required: bool = True) -> np.ndarray | None:
        if key not in self.arrays:
            if required:
                raise PolicyFileError(f"{self.source}: key {key!r} is missing (an exported policy has it)")
            return None if default is None else np.asarray(default)
        try:
            return np.asarray(self.arrays[key])
        except Exception as err:  # a ragged list or another non-array
            raise self.fail(key, f"is not an array: {err}") from None

    def text(self, key: str, default: str | None = None, allowed: tuple[str, ...] | None = None) -> str:
        arr = self.get(key, default, required=default is None)
        if arr.shape != () or arr.dtype.kind != "U":
            raise self.fail(key, f"must be one string, got dtype {arr.dtype} and shape {arr.shape}")
        value = str(arr)
        if allowed is not None and value not in allowed:
            raise self.fail(key, f"must be one of {list(allowed)}, got {value!r}")
        return value

    def integer(self, key: str, minimum: int, default: int | None = None, maximum: int | None = None) -> int:
        arr = self.get(key, default, required=default is None)
        if arr.shape != () or arr.dtype.kind not in "iu":
            raise self.fail(key, f"must be one integer, got {arr!r} (dtype {arr.dtype}, shape {arr.shape})")
        value = int(arr)
        if value < minimum or (maximum is not None and value > maximum):
            bound = f"≥ {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
            raise self.fail(key, f"must be an integer {bound}, got {value}")
        return value

    def scalar(self, key: str, default: float | None = None, positive: bool = False, allow_inf: bool = False) -> float:
        arr = self.get(key, default, required=default is None)
        if arr.shape != () or arr.dtype.kind not in "fiu":
            raise self.fail(key, f"must be one number, got {arr!r} (dtype {arr.dtype}, shape {arr.shape})")
        value = float(arr)
        if np.isnan(value) or (np.isinf(value) and not (allow_inf and value > 0)):
            raise self.fail(key, f"must be finite{' or +inf' if allow_inf else ''}, got {value}")
        if positive and not value > 0:
            raise self.fail(key, f"must be > 0, got {value}")
        return value

    def floats(self, key: str, shape: tuple[int, ...]) -> np.ndarray:
        arr = self.get(key)
        if arr.dtype.kind != "f":
            raise self.fail(key, f"must hold floating-point numbers, got dtype {arr.dtype}")
        if arr.shape != shape:
            raise self.fail(key, f"must have shape {shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise self.fail(key, f"must be finite, but holds {int(np.sum(~np.isfinite(arr)))} NaN or ±inf entries")
        return arr

    def matrix(self, key: str, rows: int | None, columns: int) -> np.ndarray:
        arr = self.get(key)
        if arr.dtype != np.float32:
            raise self.fail(key, f"must be float32 (the exported weights), got dtype {arr.dtype}")
        if arr.ndim != 2:
            raise self.fail(key, f"must be a 2-D weight matrix (out, in), got shape {arr.shape}")
        return self.floats(key, (arr.shape[0] if rows is None else rows, columns))

    def json_object(self, key: str) -> dict[str, Any]:
        text = self.text(key, default="{}")
        try:
            value = json.loads(text)
        except ValueError as err:
            raise self.fail(key, f"must be JSON: {err}") from None
        if not isinstance(value, dict):
            raise self.fail(key, f"must be a JSON object, got {type(value).__name__}")
        return value


def mlp_arrays(layers: list[tuple[np.ndarray, np.ndarray]], *, activation: str = "tanh", output: str = "clip",
               mean_clip: float = float("inf"), algo: str = "ppo") -> dict[str, Any]:
    """The MLP's arrays of a policy file from its layers' ``(W, b)`` (``W`` of shape
    ``(outputs, inputs)``), the hidden layers' ``activation``, the head's ``output`` (``"clip"`` or
    ``"tanh"``) and the SAC mean's ``mean_clip``; the exporters and hand-built files add the
    normalisation, format and metadata keys."""
    arrays: dict[str, Any] = {
        "n_layers": np.int64(len(layers)),
        "activation": np.str_(activation),
        "output": np.str_(output),
        "mean_clip": np.float64(mean_clip),
        "algo": np.str_(algo),
    }
    for i, (w, b) in enumerate(layers):
        arrays[f"W{i}"], arrays[f"b{i}"] = w, b
    return arrays


def check_policy_arrays(arrays: dict[str, Any], source: str = "") -> dict[str, Any]:
    """The checked contents of an exported policy's ``arrays`` (from ``source``, for messages):
    ``weights`` (float64, ``(in, out)``), ``biases``, ``activation``, ``output``, ``mean_clip``,
    ``history``, ``obs_size``, ``action_low``/``action_high`` (float32, m/s and rad/s),
    ``obs_norm`` and its ``obs_mean``/``obs_var``/``obs_eps``/``obs_clip``, ``algo``,
    ``env_settings``, ``metadata``. :class:`PolicyFileError` naming ``source`` and the key for
    anything missing or wrong."""
    c = _Checker(arrays, source)
    if c.text("format") != FORMAT:
        raise c.fail("format", f"must be {FORMAT!r}: this is not an exported policy")
    c.integer("format_version", minimum=min(FORMAT_VERSIONS), maximum=max(FORMAT_VERSIONS), default=1)
    n = c.integer("n_layers", minimum=1, maximum=MAX_LAYERS)
    history = c.integer("history", minimum=1, maximum=10_000)
    obs_size = c.integer("obs_size", minimum=1, maximum=1_000_000)
    out: dict[str, Any] = {"history": history, "obs_size": obs_size}
    weights, biases = [], []
    width = history * obs_size  # the first layer takes the stacked observations
    for i in range(n):
        w = c.matrix(f"W{i}", ACTION_SIZE if i == n - 1 else None, width)
        width = w.shape[0]
        b = c.floats(f"b{i}", (width,))
        if b.dtype != np.float32:
            raise c.fail(f"b{i}", f"must be float32 (the exported biases), got dtype {b.dtype}")
        biases.append(b.astype(np.float64))
        weights.append(w.astype(np.float64).T.copy())
    extra = sorted(k for k in arrays if k[:1] in "Wb" and k[1:].isdigit() and int(k[1:]) >= n)
    if extra:
        raise c.fail(extra[0], f"is a layer beyond n_layers = {n} (layers W0..W{n - 1})")
    out.update(weights=weights, biases=biases)
    out["activation"] = c.text("activation", allowed=ACTIVATIONS)
    out["output"] = c.text("output", allowed=OUTPUTS)
    out["mean_clip"] = c.scalar("mean_clip", default=np.inf, positive=True, allow_inf=True)
    low = c.floats("action_low", (ACTION_SIZE,)).astype(np.float32)
    high = c.floats("action_high", (ACTION_SIZE,)).astype(np.float32)
    if not np.all(low <= high):
        raise c.fail("action_low", f"must be ≤ action_high entry by entry, got {low.tolist()} > {high.tolist()}")
    out.update(action_low=low, action_high=high)
    out["obs_norm"] = bool(c.integer("obs_norm", minimum=0, maximum=1, default=0))
    if out["obs_norm"]:
        n_in = history * obs_size
        out["obs_mean"] = c.floats("obs_mean", (n_in,)).astype(np.float64)
        var = c.floats("obs_var", (n_in,)).astype(np.float64)
        if np.any(var < 0):
            raise c.fail("obs_var", "must be ≥ 0 (a variance)")
        eps = c.scalar("obs_eps", positive=True)
        out["obs_scale"] = 1.0 / np.sqrt(var + eps)
        if not np.all(np.isfinite(out["obs_scale"])):
            raise c.fail("obs_eps", f"is too small: 1 / sqrt(obs_var + obs_eps) overflows (obs_eps = {eps})")
        out["obs_var"], out["obs_eps"] = var, eps
        out["obs_clip"] = c.scalar("obs_clip", positive=True)
    out["algo"] = c.text("algo", default="")
    out["env_settings"] = c.json_object("env_json")
    out["metadata"] = c.json_object("meta_json")
    return out


def check_residual_arrays(arrays: dict[str, Any], source: str = "") -> dict[str, Any]:
    """The checked contents of a residual policy file (:mod:`baselines.residual`): every key of
    :func:`check_policy_arrays` (its MLP, whose ``obs_size`` must be the feature layout's size,
    ``history`` 1, ``output`` ``"clip"``), and ``delta_max`` (float64 ``(2,)``, m/s and rad/s: the
    MLP's ``action_high``, with ``action_low = −action_high``), ``features`` (a known layout),
    ``gate_window`` (integer 3–10000 samples), ``gate_kappa`` (0–100], ``gate_floor`` (0–10] m/s,
    ``gate_feedforward`` (0 or 1, default 0: whether the correction carries the goal's velocity),
    ``gate_relay`` (0 or 1, default 0: whether a follower parent's motion counts only as far as that
    parent's own gate is open, eq. R5' of ``docs/residual.md``),
    ``nf_options`` (the JSON object ``nf_json``: navigation-function options) and
    ``nf_options_given`` (its keys). :class:`PolicyFileError` naming ``source`` and the key."""
    c = _Checker(arrays, source)
    if c.text("format") != RESIDUAL_FORMAT:
        raise c.fail("format", f"must be {RESIDUAL_FORMAT!r}: this is not a residual policy file")
    c.integer("format_version", minimum=1, maximum=1, default=1)
    layout = c.text("features", allowed=tuple(RESIDUAL_FEATURES))
    size = c.integer("obs_size", minimum=1)
    if size != RESIDUAL_FEATURES[layout]:
        raise c.fail("obs_size", f"must be {RESIDUAL_FEATURES[layout]} (the {layout!r} features), got {size}")
    if c.integer("history", minimum=1) != 1:
        raise c.fail("history", "must be 1: the residual's features carry the parents' motion, not a stack")
    out = check_policy_arrays({**arrays, "format": np.str_(FORMAT)}, source)
    if out["output"] != "clip":
        raise c.fail("output", f"must be 'clip' (δ = g · δ_max · clip(MLP, −1, 1)), got {out['output']!r}")
    high = out["action_high"].astype(np.float64)
    if np.any(high < 0) or not np.array_equal(out["action_low"], -out["action_high"]):
        raise c.fail("action_low", f"must be −action_high with action_high ≥ 0 (the bound δ_max), got "
                     f"{out['action_low'].tolist()} and {out['action_high'].tolist()}")
    out["delta_max"] = high
    out["features"] = layout
    out["gate_window"] = c.integer("gate_window", minimum=3, maximum=10_000)
    kappa = c.scalar("gate_kappa", positive=True)
    if kappa > 100:
        raise c.fail("gate_kappa", f"must be in (0, 100] standard deviations, got {kappa}")
    floor = c.scalar("gate_floor", positive=True)
    if floor > 10:
        raise c.fail("gate_floor", f"must be in (0, 10] m/s, got {floor}")
    out["gate_kappa"], out["gate_floor"] = kappa, floor
    out["gate_feedforward"] = bool(c.integer("gate_feedforward", minimum=0, maximum=1, default=0))
    out["gate_relay"] = bool(c.integer("gate_relay", minimum=0, maximum=1, default=0))
    out["nf_options"] = c.json_object("nf_json")
    out["nf_options_given"] = sorted(out["nf_options"])
    return out


def file_format(path: str | Path) -> str:
    """The ``format`` string of the policy file at ``path`` (:class:`PolicyFileError` for a file that
    cannot be read or has none)."""
    arrays = read_policy_arrays(path)
    return _Checker(arrays, str(path)).text("format")
