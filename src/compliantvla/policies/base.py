"""The Policy protocol. The action format it speaks lives in :mod:`compliantvla.formats`.

``ACTION_DIM``, ``POSITION_SCALE_M``, ``ROTATION_SCALE_RAD``, ``PolicyError``, ``ActionChunk`` and
``validate_actions`` are re-exported here for code that imported them from this module.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from compliantvla.formats import (  # noqa: F401  (re-exported)
    ACTION_DIM,
    POSITION_SCALE_M,
    ROTATION_SCALE_RAD,
    ActionChunk,
    PolicyError,
    validate_actions,
)


@runtime_checkable
class Policy(Protocol):
    """Anything that maps an observation to an action chunk.

    ``obs`` is an :class:`compliantvla.formats.Observation`. Implementations: stand-in scripted
    policies (``policies.scripted``), websocket clients for openpi servers, replayers.
    """

    name: str

    def reset(self, seed: int) -> None: ...

    def infer(self, obs: Any) -> ActionChunk: ...
