"""Build the policy an evaluation names, from plain config, inside the worker process.

``PolicySpec`` is what ``eval``/``run`` read from ``--policy``, ``--policy-host``, ``--policy-port``,
``--policy-api-key-env`` and ``--policy-replay``: plain, picklable data (the API key itself never
travels: the worker reads it from the named environment variable, and it is never written to
results). :func:`make_policy` turns it into a :class:`~compliantvla.policies.base.Policy`:

| kind          | policy                                                                 | default port |
|---------------|------------------------------------------------------------------------|--------------|
| ``scripted``  | the task's stand-in (``policies/scripted``), in process                | -            |
| ``replay``    | ``ReplayPolicy`` over ``--policy-replay PATH``, in process             | -            |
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

POLICY_KINDS = ("scripted", "openpi", "openvla-oft", "rdt", "replay")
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
        connect_tries: connection attempts (with exponential backoff) before an episode fails.
        timeout_s: limit on one request.
    """

    kind: str = "scripted"
    host: str = "127.0.0.1"
    port: int | None = None
    api_key_env: str | None = None
    replay_path: str | None = None
    connect_tries: int = 5
    timeout_s: float = 120.0

    def __post_init__(self) -> None:
        if self.kind not in POLICY_KINDS:
            raise ValueError(f"unknown policy {self.kind!r}; expected one of {', '.join(POLICY_KINDS)}")
        if self.kind == "replay" and not self.replay_path:
            raise ValueError("--policy replay needs --policy-replay PATH")
        if self.kind == "replay" and not os.path.isfile(self.replay_path or ""):
            raise ValueError(f"replay file {self.replay_path} does not exist")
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
        return out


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
