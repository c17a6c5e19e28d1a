"""Rotations as unit quaternions: the one implementation the tool poses and the device bridge use.

Like ``trimesh.transformations``: numpy-first functions of one rotation at a time.

- Quaternions are (4,) float arrays **x, y, z, w** (ROS order, scalar last); "unit" means
  |q| = 1. q and -q are the same rotation.
- Rotation matrices are (3, 3) float arrays R whose columns are the rotated frame's axes in the
  reference frame: a vector v of the rotated frame is ``R @ v`` in the reference frame.
- The product a * b (:func:`quaternion_multiply`) applies b first, then a, as R(a) @ R(b).

The functions are plain Python over numpy and math and are also valid numba nopython code: a
numba kernel cannot call them directly but calls ``numba.njit(...)(function)`` of them, which
:mod:`.tools` builds (cache=True) for the ones its kernels need, so there is one implementation
whether it runs in the interpreter or in a kernel. This module imports only numpy and math, so
the device bridge loads it at no cost (no numba, fcl or trimesh import, no JIT warm-up).
"""
from __future__ import annotations

import math

import numpy as np


def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b: the rotation b, then a.

    a, b : (4,) float, x y z w
    returns : (4,) float, x y z w (unit if a and b are)
    """
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array((aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz))


def quaternion_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (x, y, z negated): the inverse rotation of a unit quaternion.

    q : (4,) float, x y z w
    returns : (4,) float, x y z w
    """
    return np.array((-q[0], -q[1], -q[2], q[3]))


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (numba-compatible: :mod:`.tools` kernels use it).

    q : (4,) float, x y z w, unit (not normalised here)
    returns : (3, 3) float; its columns are the rotated frame's axes
    """
    x, y, z, w = q[0], q[1], q[2], q[3]
    r = np.empty((3, 3))
    r[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    r[0, 1] = 2.0 * (x * y - z * w)
    r[0, 2] = 2.0 * (x * z + y * w)
    r[1, 0] = 2.0 * (x * y + z * w)
    r[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    r[1, 2] = 2.0 * (y * z - x * w)
    r[2, 0] = 2.0 * (x * z - y * w)
    r[2, 1] = 2.0 * (y * z + x * w)
    r[2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return r


def quaternion_slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical linear interpolation along the shorter arc (numba-compatible: :mod:`.tools`
    kernels use it).

    q0, q1 : (4,) float arrays, x y z w, unit
    s : fraction of the way from q0 (0) to q1 (1)
    returns : (4,) float, unit; a copy of q0 at s = 0 and of q1 at s = 1 exactly (q1 itself, not
        -q1, even when the shorter arc goes to -q1). Nearly equal rotations (cos of half the
        angle above 0.9995) are interpolated linearly and normalised.
    """
    if s == 0.0:
        return q0.copy()
    if s == 1.0:
        return q1.copy()
    dot = q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3]
    sign = 1.0
    if dot < 0.0:
        sign, dot = -1.0, -dot
    if dot > 0.9995:
        a, b = 1.0 - s, s * sign
    else:
        theta = math.acos(dot)
        a = math.sin((1.0 - s) * theta) / math.sin(theta)
        b = sign * math.sin(s * theta) / math.sin(theta)
    q = a * q0 + b * q1
    return q / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])


def quaternion_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Unit quaternion of fixed-axis roll about x, then pitch about y, then yaw about z (as ROS
    tf2 ``setRPY``: R = Rz(yaw) Ry(pitch) Rx(roll)).

    roll, pitch, yaw : rad
    returns : (4,) float, x y z w
    """
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array((sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy))


def normalized_quaternion(q: np.ndarray, min_norm: float = 1e-9,
                          max_norm: float = math.inf) -> np.ndarray | None:
    """q / |q|, or None if q is not a rotation one should trust.

    q : 4 numbers, x y z w (any array-like of 4 elements)
    min_norm, max_norm : the norm must lie strictly between them (the default refuses only zero;
        a device driver's quaternion far from unit length means a broken message, so the bridge
        asks for about unit length)
    returns : (4,) float64, unit; None if q has a NaN or infinite element or its norm is out of
        range
    Raises ValueError if q does not hold exactly 4 elements.
    """
    q = np.asarray(q, dtype=np.float64).reshape(4)
    norm = float(np.sqrt(q @ q))
    if not (math.isfinite(norm) and min_norm < norm < max_norm):
        return None
    return q / norm
