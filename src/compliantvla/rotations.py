"""Rotation and quaternion helpers, numpy only: the one implementation of each used everywhere.

Conventions:

- A quaternion is a length-4 array **(w, x, y, z)** (scalar first) unless a function's name says
  otherwise: :func:`quat_xyzw_to_axis_angle` takes robosuite's scalar-last **(x, y, z, w)**.
- A rotation matrix ``R`` (3, 3) maps vectors of the rotated frame into the reference frame
  (``base_R_tcp``); rotations compose on the left (``R_new = exp(dr) @ R`` turns ``R`` by ``dr``
  about axes of the reference frame).
- A rotation vector (axis-angle) is ``angle * unit_axis`` [rad], shape (3,).

These run in the 1 kHz loop (``orientation_error`` at every tick): each function keeps the exact
floating-point operations it had when it lived in ``controller.py``, so results stay bit-identical.
This module imports nothing from compliantvla (``formats.py`` builds on it).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "axis_angle_to_mat",
    "cross3",
    "mat_to_quat",
    "mat_to_rotvec",
    "orientation_error",
    "quat_conj",
    "quat_log",
    "quat_mul",
    "quat_xyzw_to_axis_angle",
    "rotvec_to_mat",
    "rotvec_to_xyz_euler",
    "skew",
]


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross(a, b)`` of two 3-vectors, bit for bit (the same products and differences), at a
    small fraction of its cost: ``np.cross`` spends ~50 us in axis handling on a 2-core box, more
    than a whole MuJoCo step, and the wrench read calls it at every physics tick."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix ``[v]_x`` (3, 3) of a 3-vector: ``skew(v) @ u == cross(v, u)``."""
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def mat_to_quat(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's branches)."""
    m = rot
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    q /= math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q if q[0] >= 0 else -q


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of two (w, x, y, z) quaternions (the rotation ``b`` then ``a``)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate of a (w, x, y, z) quaternion (the inverse rotation for a unit quaternion)."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_log(q: np.ndarray) -> np.ndarray:
    """Unit (w, x, y, z) quaternion -> rotation vector (3,) [rad], angle in [0, pi] (shortest way)."""
    if q[0] < 0:
        q = -q
    v = q[1:]
    s = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if s < 1e-12:
        return 2.0 * v
    return 2.0 * np.arctan2(s, q[0]) * v / s


def mat_to_rotvec(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> rotation vector (3,) [rad], angle in [0, pi]."""
    return quat_log(mat_to_quat(rot))


def axis_angle_to_mat(unit_axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues: a rotation of ``angle_rad`` about ``unit_axis`` (3,), which must have norm 1."""
    kx = skew(unit_axis)
    return np.eye(3) + np.sin(angle_rad) * kx + (1 - np.cos(angle_rad)) * (kx @ kx)


def rotvec_to_mat(rv: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] -> rotation matrix (3, 3) (Rodrigues; identity below 1e-12 rad)."""
    th = float(np.linalg.norm(rv))
    if th < 1e-12:
        return np.eye(3)
    return axis_angle_to_mat(rv / th, th)


def orientation_error(rot_desired: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Rotation vector e (reference frame) with ``R_d = exp(e) R``, the shortest rotation."""
    return quat_log(mat_to_quat(rot_desired @ rot.T))


def quat_xyzw_to_axis_angle(quat_xyzw: np.ndarray) -> np.ndarray:
    """Scalar-last (x, y, z, w) quaternion -> rotation vector (3,) [rad], as robosuite's
    ``quat2axisangle`` (the one openpi's LIBERO example builds its state with).

    Unlike :func:`quat_log` it does not pick the shortest way: w < 0 gives an angle above pi, as
    in robosuite, because the LIBERO models were trained on exactly these values.
    """
    q = np.array(quat_xyzw, dtype=np.float64)
    q[3] = np.clip(q[3], -1.0, 1.0)
    den = np.sqrt(1.0 - q[3] * q[3])
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return (q[:3] * 2.0 * np.arccos(q[3])) / den


def rotvec_to_xyz_euler(rotvec_rad: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] -> intrinsic XYZ Euler angles (a, b, c) [rad] with
    ``R = Rx(a) Ry(b) Rz(c)`` (ManiSkill's ``pd_ee_delta_pose`` rotation input)."""
    r = rotvec_to_mat(np.asarray(rotvec_rad, dtype=np.float64))
    b = np.arcsin(np.clip(r[0, 2], -1.0, 1.0))
    a = np.arctan2(-r[1, 2], r[2, 2])
    c = np.arctan2(-r[0, 1], r[0, 0])
    return np.array([a, b, c])
