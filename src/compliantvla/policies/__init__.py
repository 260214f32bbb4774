"""Policies: the Policy protocol, stand-in scripted policies, clients for real VLA servers."""

from compliantvla.formats import (
    ACTION_DIM,
    POSITION_SCALE_M,
    ROTATION_SCALE_RAD,
    ActionChunk,
    PolicyError,
    validate_actions,
)
from compliantvla.policies.base import Policy

__all__ = [
    "ACTION_DIM",
    "POSITION_SCALE_M",
    "ROTATION_SCALE_RAD",
    "ActionChunk",
    "Policy",
    "PolicyError",
    "validate_actions",
]
