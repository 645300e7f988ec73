"""Run the episodes of ``formation-env compare`` as Ray tasks (extra ``ray``).

:func:`run_jobs` takes the list of :class:`formation_env.apps.compare.Job` the local
process pool gets and returns the same list of
:class:`formation_env.apps.compare.Episode`, in the same order. Every job builds its
own env and policy from its names and seeds (:func:`formation_env.apps.compare.run_job`),
so the results are the same as a local run with the same seeds, whatever the
cluster and however the jobs are batched.

Jobs are sent in contiguous batches (one Ray task runs a batch one episode
after the other), by default about four batches per CPU of the cluster and at
most :data:`MAX_BATCH` episodes each, so that the cost of a task (scheduling,
serialisation, a round trip) stays small against the episodes it runs.

Where it runs (``address``, as for ``ray.init``):

* ``None``: Ray's default: the cluster in ``RAY_ADDRESS`` or one started on this
  machine with ``ray start``, else a new local Ray instance with every CPU;
* ``"local"``: always a new local instance;
* ``"auto"`` or ``"host:port"``: an existing cluster; ``"ray://host:10001"``: a
  cluster through the Ray Client.

If Ray is already initialised in this process (``ray.init`` called by the
caller) that session is used as it is and left running; otherwise the session
started here is shut down at the end. The workers of a remote cluster need the
same ``formation-env`` installed and, for ``.npz`` policies, the files at the
same paths.

This module imports Ray only inside its functions: without the extra,
``formation_env.apps.compare`` works as before and asking for Ray raises
:class:`RayNotInstalled`, whose message says what to install.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

from formation_env.apps.jobs import run_job
from formation_env.apps.rollout import ProgressBar

#: what to install for the Ray features
INSTALL_HINT = "pip install 'formation-env[ray]'"
#: the most episodes one Ray task runs
MAX_BATCH = 32
#: batches per CPU of the cluster (more than one, so that uneven episodes even out)
BATCHES_PER_CPU = 4


class RayNotInstalled(ImportError):
    """Ray (the ``ray`` extra) is not installed; the message says what to install."""


class RayConnectionFailed(ValueError):
    """``ray.init`` could not reach the cluster at the address given (a bad ``--ray`` value)."""


def require_ray(feature: str = "this") -> Any:
    """The ``ray`` module, or :class:`RayNotInstalled` naming ``feature`` and what to install."""
    try:
        import ray
    except ImportError as err:
        raise RayNotInstalled(
            f"{feature} needs Ray, which is not installed ({err}); install the 'ray' extra: {INSTALL_HINT}"
        ) from None
    return ray


def connect(address: str | None = None, **init_kwargs: Any) -> bool:
    """Make sure Ray is initialised: use the session of this process if there is one, else
    ``ray.init(address, **init_kwargs)`` (no dashboard, quiet). Returns whether a session was
    started here (the caller then shuts it down). :class:`RayConnectionFailed` if the cluster at
    ``address`` cannot be reached."""
    ray = require_ray("running on Ray")
    if ray.is_initialized():
        return False
    kwargs = {"include_dashboard": False, "logging_level": "warning", **init_kwargs}
    if address is not None and str(address).startswith("ray://"):
        kwargs.pop("include_dashboard")  # the Ray Client does not take it
    try:
        ray.init(address=address, **kwargs)
    except ConnectionError as err:
        raise RayConnectionFailed(f"cannot connect to Ray at {address!r}: {err}") from None
    return True


def cluster_info(address: str | None = None) -> dict[str, Any]:
    """Where Ray runs: the address asked for, the cluster's address, alive nodes, CPUs, versions."""
    ray = require_ray("running on Ray")
    try:
        resources = ray.cluster_resources()
    except Exception:  # noqa: BLE001 - the client may not expose everything
        resources = {}
    try:
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        hosts = sorted({str(n.get("NodeManagerAddress", "?")) for n in nodes})
    except Exception:  # noqa: BLE001
        nodes, hosts = [], []
    try:
        gcs = ray.get_runtime_context().gcs_address
    except Exception:  # noqa: BLE001
        gcs = None
    return {
        "backend": "ray",
        "address": address if address is not None else "default",
        "cluster": gcs,
        "client": bool(address is not None and str(address).startswith("ray://")),
        "nodes": len(nodes),
        "hosts": hosts,
        "cpus": float(resources.get("CPU", 0.0)),
        "ray": ray.__version__,
    }


def batch_size(n_jobs: int, cpus: float) -> int:
    """Episodes per Ray task: about :data:`BATCHES_PER_CPU` batches per CPU, 1 … :data:`MAX_BATCH`."""
    slots = max(1, int(cpus))
    return max(1, min(MAX_BATCH, math.ceil(n_jobs / (BATCHES_PER_CPU * slots))))


def batches(jobs: Sequence[Any], size: int) -> list[list[Any]]:
    """``jobs`` cut into contiguous batches of ``size`` (the last may be shorter), in order."""
    if size < 1:
        raise ValueError(f"batch size must be ≥ 1, got {size}")
    return [list(jobs[i:i + size]) for i in range(0, len(jobs), size)]


def _run_batch(jobs: list[Any]) -> list[Any]:

    return [run_job(job) for job in jobs]


def run_jobs(
    jobs: Sequence[Any],
    address: str | None = None,
    *,
    batch: int | None = None,
    progress: bool = False,
    label: str = "compare (ray)",
    bar: Any = None,
    **init_kwargs: Any,
) -> tuple[list[Any], dict[str, Any]]:
    """Run every :class:`~formation_env.apps.compare.Job` of ``jobs`` as Ray tasks, ``batch`` episodes
    per task (default :func:`batch_size`); return the :class:`~formation_env.apps.compare.Episode` list,
    in the order of ``jobs``, and where it ran (:func:`cluster_info` plus the batching and the
    wall time in s). ``bar`` (a :class:`~formation_env.apps.rollout.ProgressBar`) is updated instead of a
    bar of its own, and left open for the phases that follow. ``address`` and ``init_kwargs`` go to
    ``ray.init`` if Ray is not initialised yet (see the module docstring)."""

    ray = require_ray("compare --ray")
    started = time.perf_counter()
    owned = connect(address, **init_kwargs)
    try:
        info = cluster_info(address)
        size = batch_size(len(jobs), info["cpus"]) if batch is None else int(batch)
        groups = batches(jobs, size)
        task = ray.remote(num_cpus=1, max_retries=2)(_run_batch)
        own_bar = bar is None
        if own_bar:
            bar = ProgressBar(len(jobs), label, enabled=progress)
        refs = [task.remote(group) for group in groups]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list[list[Any] | None] = [None] * len(refs)
        pending, done = list(refs), 0
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                i = index[ref]
                results[i] = ray.get(ref)
                done += len(groups[i])
            bar.update(done)
        if own_bar:
            bar.close(done)
        episodes = [ep for group in results for ep in group]  # type: ignore[union-attr]
        info.update(batch=size, tasks=len(groups), seconds=time.perf_counter() - started)
        return episodes, info
    finally:
        if owned:
            ray.shutdown()


def describe(executor: dict[str, Any]) -> str:
    """One line saying where the episodes ran (from :func:`run_jobs`'s info, or a local pool's
    ``{"backend": "local", "workers": n}``)."""
    if executor.get("backend") != "ray":
        n = executor.get("workers", 1)
        return f"ran locally in {n} process{'es' if n != 1 else ''}"
    where = "through the Ray Client" if executor.get("client") else "on Ray"
    hosts = executor.get("hosts") or []
    return (
        f"ran {where} (address {executor.get('address')}, cluster {executor.get('cluster')}, "
        f"{executor.get('nodes')} node(s){': ' + ', '.join(hosts) if hosts else ''}, "
        f"{executor.get('cpus', 0):g} CPUs, Ray {executor.get('ray')}): "
        f"{executor.get('tasks')} tasks of ≤ {executor.get('batch')} episodes"
    )
