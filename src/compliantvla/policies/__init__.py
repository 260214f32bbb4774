"""Policies: the Policy protocol, stand-in scripted policies, clients for real VLA servers."""

from compliantvla.policies.base import (
    ACTION_DIM,
    POSITION_SCALE_M,
    ROTATION_SCALE_RAD,
    ActionChunk,
    Policy,
    PolicyError,
    validate_actions,
)

__all__ = [
    "ACTION_DIM",
    "POSITION_SCALE_M",
    "ROTATION_SCALE_RAD",
    "ActionChunk",
    "Policy",
    "PolicyError",
    "validate_actions",
]
