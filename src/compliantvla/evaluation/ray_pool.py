"""``eval --ray-address``: the evaluation's episodes on a Ray cluster, the same jobs as ``--workers``.

Each Ray actor (one CPU) plays the part of a pool worker: it keeps one env (``runner._EnvCache``)
for all the episodes it runs, rebuilt only when the task changes, and runs each episode with the
same ``runner._run_one`` as the process pool. The driver (the ``eval`` process) hands every actor
one episode at a time and gives it the next as soon as its result is back, so the actors stay busy
and each record reaches ``DIR/episodes.jsonl`` (appended and fsync-ed by the one journal writer, the
driver) and the progress line the moment it is done. ``env.reset(seed)`` sets the whole initial
state, so the records equal ``--workers 1``'s whatever actor ran which episode
(``tests/test_ray.py``).

Files: an actor runs its episode into a scratch folder on its own node and returns the files it
wrote (trace, tick log, video, ``.rrd``) with the record; the driver writes them under ``--out``
(temporary name, fsync, rename) before the record is journalled, as the process pool does. So a
remote cluster needs no shared file system, only compliantvla installed on its nodes.

Ray (the ``ray`` extra, ray==2.60.0) is imported only here. ``address`` is what ``ray.init`` takes:
``auto`` (the cluster ``ray start --head`` started on this machine), ``HOST:PORT`` (its GCS) or
``ray://HOST:PORT`` (Ray Client, needs ``ray[client]``).
"""

from __future__ import annotations

import importlib.util
import logging
import os
import shutil
import socket
import tempfile
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

from compliantvla.evaluation.runner import EvalConfig, _EnvCache, _run_one

if TYPE_CHECKING:
    from compliantvla.evaluation.journal import EpisodeKey

__all__ = ["RayConnectionError", "RayUnavailableError", "probe_address", "require_ray", "run_on_ray"]

# the environment the actors get from the driver: thread counts and the headless GL backend
FORWARDED_ENV_VARS = (
    "OPENBLAS_NUM_THREADS",
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "MUJOCO_GL",
    "PYOPENGL_PLATFORM",
)


class RayUnavailableError(RuntimeError):
    """Ray is not installed (``--ray-address`` needs the ``ray`` extra)."""


class RayConnectionError(ConnectionError):
    """No Ray cluster answers at the address (a one-line error, exit 1)."""


def require_ray(address: str | None = None) -> ModuleType:
    """The ``ray`` module, or ``RayUnavailableError`` saying how to install it (a ``ray://``
    ``address`` needs Ray Client's gRPC too)."""
    try:
        import ray
    except ImportError as err:
        raise RayUnavailableError(
            f"--ray-address needs Ray ({err}): pip install -e '.[ray]' (ray==2.60.0)"
        ) from None
    if address is not None and address.startswith("ray://") and importlib.util.find_spec("grpc") is None:
        raise RayUnavailableError(
            f"--ray-address {address}: Ray Client needs grpcio: pip install 'ray[client]==2.60.0' "
            "(or run eval on a cluster node with --ray-address auto)"
        )
    return ray


class EpisodeActor:
    """One Ray actor: an env kept for all its episodes (the pool worker's ``_EnvCache``)."""

    def __init__(self) -> None:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        self.envs = _EnvCache()

    def run(
        self, task: str, stage: str, seed: int, cfg: EvalConfig, with_files: bool
    ) -> tuple[dict, int, dict[str, bytes]]:
        """One episode: (record, envs this actor built so far, the files it wrote by path relative
        to the output folder; none unless ``with_files``)."""
        scratch = Path(tempfile.mkdtemp(prefix="compliantvla-ray-"))
        try:
            trace_dir = None
            if with_files:
                trace_dir = scratch / "traces"
                trace_dir.mkdir()
            record = _run_one(task, stage, seed, cfg, str(trace_dir) if trace_dir else None, self.envs)
            files = {
                str(p.relative_to(scratch)): p.read_bytes()
                for p in sorted(scratch.rglob("*"))
                if p.is_file() and not p.name.startswith(".")  # never a temporary file
            }
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
        return record, self.envs.builds, files

    def close(self) -> None:
        """Close the kept env."""
        self.envs.close()


def _write_file(path: Path, data: bytes) -> None:
    """``data`` to ``path`` via a temporary file, fsync and a rename (never half-written)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


CONNECT_PROBE_S = 5.0  # how long a HOST:PORT address may take to accept a TCP connection


def probe_address(address: str) -> None:
    """Fail fast on a ``HOST:PORT`` / ``ray://HOST:PORT`` nothing listens at (``ray.init`` itself
    retries such an address for minutes); ``auto`` and ``local`` are Ray's to resolve."""
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        socket.create_connection(
            (host.strip("[]") or "127.0.0.1", int(port)), timeout=CONNECT_PROBE_S
        ).close()
    except OSError as err:
        raise RayConnectionError(
            f"--ray-address {address}: no Ray cluster answers there ({err.strerror or err}); start one with "
            "`ray start --head` and pass the address it prints"
        ) from None


def _connect(ray: ModuleType, address: str) -> bool:
    """Connect this process to the cluster at ``address``; False when it already was."""
    if ray.is_initialized():
        return False
    probe_address(address)
    env_vars = {k: os.environ[k] for k in FORWARDED_ENV_VARS if k in os.environ}
    try:
        ray.init(
            address=address,
            logging_level=logging.WARNING,
            log_to_driver=False,  # the actors' output would garble the progress line
            runtime_env={"env_vars": env_vars} if env_vars else None,
        )
    except ImportError:
        raise
    except Exception as err:  # no cluster there, a refused connection, a bad address
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        hint = " (start one with `ray start --head`)" if address == "auto" else ""
        raise RayConnectionError(
            f"--ray-address {address}: cannot connect to a Ray cluster{hint}: {first}"
        ) from None
    return True


def _cause(ray: ModuleType, err: BaseException) -> BaseException:
    """The exception an actor's episode raised (a ``RayTaskError`` wraps it), else ``err``."""
    if isinstance(err, ray.exceptions.RayTaskError) and isinstance(err.cause, BaseException):
        return err.cause
    return err


def run_on_ray(
    cfg: EvalConfig,
    jobs: list[EpisodeKey],
    trace_dir: str | None,
    finished: Callable[[EpisodeKey, dict], None],
) -> int:
    """Run ``jobs`` on the cluster at ``cfg.ray_address``; ``finished(key, record)`` is called in
    this process for each, as it comes back (after its files are written under ``trace_dir``'s
    parent). Returns how many envs the actors built in all.

    Actors: ``cfg.workers`` of them, or one per CPU of the cluster when it is 0; never more than
    there are jobs. Raises ``RayUnavailableError`` without Ray, ``RayConnectionError`` without a
    cluster, and an episode's own exception as the process pool would.
    """
    assert cfg.ray_address is not None
    ray = require_ray(cfg.ray_address)
    connected_here = _connect(ray, cfg.ray_address)
    out_dir = Path(trace_dir).parent if trace_dir else None
    actors: list[Any] = []
    try:
        n_actors = cfg.workers if cfg.workers > 0 else int(ray.cluster_resources().get("CPU", 1))
        n_actors = max(1, min(n_actors, len(jobs)))
        remote_actor = ray.remote(num_cpus=1)(EpisodeActor)
        actors = [remote_actor.remote() for _ in range(n_actors)]
        queue = list(reversed(jobs))  # popped from the end: run order as queued
        running: dict[Any, tuple[int, EpisodeKey]] = {}

        def submit(i: int) -> None:
            key = queue.pop()
            ref = actors[i].run.remote(key.task, key.stage, key.seed, cfg, out_dir is not None)
            running[ref] = (i, key)

        for i in range(n_actors):
            if queue:
                submit(i)
        builds: dict[int, int] = {}
        while running:
            ready, _ = ray.wait(list(running), num_returns=1)
            i, key = running.pop(ready[0])
            try:
                record, n_built, files = ray.get(ready[0])
            except Exception as err:
                raise _cause(ray, err) from None
            builds[i] = max(n_built, builds.get(i, 0))
            if queue:
                submit(i)  # the actor is free: keep it busy while this record is written
            if out_dir is not None:
                for rel, data in files.items():
                    _write_file(out_dir / rel, data)
            finished(key, record)
        ray.get([actor.close.remote() for actor in actors])  # every env closed where it ran
        return sum(builds.values())
    finally:
        for actor in actors:  # free the CPUs (after an error: at once, episodes still running too)
            ray.kill(actor)
        if connected_here:
            ray.shutdown()
