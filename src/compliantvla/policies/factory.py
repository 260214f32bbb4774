"""Build the policy an evaluation names, from plain config, inside the worker process.

``PolicySpec`` is what ``eval``/``run`` read from ``--policy``, ``--policy-host``, ``--policy-port``,
``--policy-api-key-env`` and ``--policy-replay``: plain, picklable data (the API key itself never
travels: the worker reads it from the named environment variable, and it is never written to
results). :func:`make_policy` turns it into a :class:`~compliantvla.policies.base.Policy`:

| kind          | policy                                                                 | default port |
|---------------|------------------------------------------------------------------------|--------------|
| ``scripted``  | the task's stand-in (``policies/scripted``), in process                | -            |
| ``replay``    | ``ReplayPolicy`` over ``--policy replay:PATH`` (or ``--policy-replay``), in process | - |
| ``module``    | your own: ``--policy MODULE:FACTORY`` calls ``FACTORY()`` per episode, in process | - |
| ``openpi``    | ``OpenPIClient``: Pi0/Pi0.5 (``serve_policy.py``) or ``compliantvla serve`` | 8000    |
| ``openvla-oft``| ``OpenVLAOFTClient``: OpenVLA-OFT ``vla-scripts/deploy.py``            | 8777         |
| ``rdt``       | ``RDTClient``: ``compliantvla serve --policy compliantvla.policies.rdt:from_env`` | 8000 |

Network clients connect lazily (at the episode's ``reset``), so a server that is not up ends
that episode as ``error`` with the client's message instead of crashing the run. The clients run
with their default observation adapters: ``Observation`` images are upright on every backend
(``envs/libero.py`` rotates robosuite's renders), so a policy built here sends what one built
directly in Python sends.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

POLICY_KINDS = ("scripted", "openpi", "openvla-oft", "rdt", "replay", "module")
DEFAULT_PORTS = {"openpi": 8000, "openvla-oft": 8777, "rdt": 8000}
REMOTE_KINDS = frozenset(DEFAULT_PORTS)


@dataclass(frozen=True)
class PolicySpec:
    """Which policy an evaluation runs (plain data; see the module docstring).

    Attributes:
        kind: one of ``POLICY_KINDS``.
        host: policy server host (remote kinds).
        port: policy server port; ``None``: the kind's default (``DEFAULT_PORTS``).
        api_key_env: name of the environment variable holding the server's API key (openpi, rdt).
        replay_path: the recording for ``kind="replay"``.
        factory: ``"MODULE:FACTORY"`` for ``kind="module"``: your own policy, built per episode by
            calling ``FACTORY()`` (as ``compliantvla serve --policy MODULE:FACTORY`` does).
        connect_tries: connection attempts (with exponential backoff) before an episode fails.
        timeout_s: limit on one request.
    """

    kind: str = "scripted"
    host: str = "127.0.0.1"
    port: int | None = None
    api_key_env: str | None = None
    replay_path: str | None = None
    factory: str | None = None
    connect_tries: int = 5
    timeout_s: float = 120.0

    def __post_init__(self) -> None:
        if self.kind not in POLICY_KINDS:
            raise ValueError(
                f"unknown policy {self.kind!r}; expected scripted, openpi, openvla-oft, rdt, "
                "replay:PATH or MODULE:FACTORY"
            )
        if self.kind == "replay" and not self.replay_path:
            raise ValueError("--policy replay needs --policy-replay PATH")
        if self.kind == "replay":  # read it now: a missing, truncated or bad file fails here, in one
            from compliantvla.policies.replay import load_replay  # line, not in every worker

            if not os.path.isfile(self.replay_path or ""):
                raise ValueError(f"replay file {self.replay_path} does not exist")
            load_replay(self.replay_path or "")
        if self.kind == "module":  # a malformed spec or a missing module fails here, not in a worker
            import importlib.util

            module, _ = _split_factory(self.factory or "")
            try:
                found = importlib.util.find_spec(module)
            except (ImportError, ValueError):
                found = None
            if found is None:
                raise ValueError(f"policy spec {self.factory!r}: no module named {module!r} on the path")
        if self.api_key_env and not os.environ.get(self.api_key_env):
            raise ValueError(f"environment variable {self.api_key_env} (--policy-api-key-env) is not set")

    @property
    def remote(self) -> bool:
        """Whether the policy runs behind a server."""
        return self.kind in REMOTE_KINDS

    @property
    def resolved_port(self) -> int | None:
        """The port in use (the kind's default when none was given)."""
        return self.port if self.port is not None else DEFAULT_PORTS.get(self.kind)

    @property
    def needs_images(self) -> bool:
        """Whether the env must render cameras for this policy (all real VLAs do)."""
        return self.remote

    def describe(self) -> dict[str, Any]:
        """What results files record about the policy (never the API key)."""
        out: dict[str, Any] = {"kind": self.kind}
        if self.remote:
            out.update(host=self.host, port=self.resolved_port, api_key_env=self.api_key_env)
        if self.kind == "replay":
            out["replay_path"] = self.replay_path
        if self.kind == "module":
            out["factory"] = self.factory
        return out

    @classmethod
    def parse(cls, text: str, **kw: Any) -> PolicySpec:
        """A spec from the one ``--policy`` spelling every subcommand takes: a kind
        (``POLICY_KINDS``), ``replay:PATH`` or ``MODULE:FACTORY``."""
        kind, sep, rest = text.partition(":")
        if not sep:
            if text == "module":
                raise ValueError("--policy module: give MODULE:FACTORY, e.g. mypkg.policies:make")
            return cls(kind=text, **kw)
        if kind == "replay":
            return cls(kind="replay", **{**kw, "replay_path": rest})
        return cls(kind="module", **{**kw, "factory": text})


def _split_factory(spec: str) -> tuple[str, str]:
    module, sep, attr = spec.partition(":")
    if not (sep and module and attr):
        raise ValueError(f"policy spec must be 'replay:PATH' or 'MODULE:FACTORY', got {spec!r}")
    return module, attr


def load_named_policy(spec: str) -> Any:
    """Build the policy a spec names.

    - ``"replay:PATH"``: a :class:`ReplayPolicy` over the ``.json``/``.npz`` file at PATH.
    - ``"MODULE:FACTORY"``: ``importlib.import_module(MODULE)``, then ``FACTORY()`` (FACTORY may be
      dotted, e.g. ``"mypkg.policies:Registry.make_default"``); it must return an object with
      ``infer``.
    """
    import importlib

    kind, rest = _split_factory(spec)
    if kind == "replay":
        from compliantvla.policies.replay import ReplayPolicy

        return ReplayPolicy.from_file(rest)
    try:
        target: Any = importlib.import_module(kind)
    except ImportError as exc:
        raise ValueError(f"policy spec {spec!r}: cannot import module {kind!r}: {exc}") from exc
    for part in rest.split("."):
        try:
            target = getattr(target, part)
        except AttributeError as exc:
            raise ValueError(f"policy spec {spec!r}: {kind!r} has no attribute {rest!r}") from exc
    if not callable(target):
        raise ValueError(f"policy spec {spec!r}: {rest!r} is not callable")
    policy = target()
    if not callable(getattr(policy, "infer", None)):
        raise ValueError(
            f"policy spec {spec!r}: factory returned {type(policy).__name__}, which has no infer()"
        )
    return policy


def _api_key(spec: PolicySpec) -> str | None:
    if not spec.api_key_env:
        return None
    key = os.environ.get(spec.api_key_env)
    if not key:
        raise ValueError(f"environment variable {spec.api_key_env} (--policy-api-key-env) is not set")
    return key


def make_policy(spec: PolicySpec, task_id: str, severity: float = 1.0, env: Any = None) -> Any:
    """The policy ``spec`` names for ``task_id`` (``env``: the worker's env, for RDT's forward
    kinematics)."""
    if spec.kind == "scripted":
        from compliantvla.policies.scripted.registry import stand_in

        return stand_in(task_id, severity)
    if spec.kind == "replay":
        from compliantvla.policies.replay import ReplayPolicy

        assert spec.replay_path is not None
        return ReplayPolicy.from_file(spec.replay_path)
    if spec.kind == "module":
        assert spec.factory is not None
        return load_named_policy(spec.factory)
    backoff = {"connect_backoff_s": 0.5, "connect_backoff_max_s": 4.0}
    if spec.kind == "openpi":
        from compliantvla.policies.openpi import OpenPIClient

        return OpenPIClient(
            spec.host,
            spec.resolved_port,
            api_key=_api_key(spec),
            connect=False,
            connect_tries=spec.connect_tries,
            recv_timeout_s=spec.timeout_s,
            **backoff,
        )
    if spec.kind == "openvla-oft":
        from compliantvla.policies.openvla_oft import OpenVLAOFTClient

        return OpenVLAOFTClient(
            spec.host,
            spec.resolved_port,
            connect=False,
            connect_tries=spec.connect_tries,
            timeout_s=spec.timeout_s,
            **backoff,
        )
    # rdt
    from compliantvla.policies.rdt import RDTClient, mujoco_forward_kinematics

    fk = getattr(env, "forward_kinematics", None)  # ManiSkill envs: the Panda's own FK
    model = getattr(env, "model", None)
    if fk is None and model is None:
        raise ValueError("--policy rdt needs an env with a MuJoCo model or forward_kinematics()")
    return RDTClient(
        fk if fk is not None else mujoco_forward_kinematics(model),
        spec.host,
        spec.resolved_port,
        api_key=_api_key(spec),
        connect=False,
        connect_tries=spec.connect_tries,
        recv_timeout_s=spec.timeout_s,
        **backoff,
    )
