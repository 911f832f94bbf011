"""Quaternion and rotation helpers.

The `*_floats` kernels work on Python floats: for 3- and 4-vectors that is several times faster than
numpy calls, and the IMU loop runs them for every sample. The `quat_*` functions wrap them for arrays.
"""

from __future__ import annotations

import math

import numpy as np

from karnet_data.records import FloatArray

Quat = tuple[float, float, float, float]  # (w, x, y, z)
Rot = tuple[float, float, float, float, float, float, float, float, float]  # row-major 3x3


def rot_floats(w: float, x: float, y: float, z: float) -> Rot:
    return (
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
        2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y),
    )  # fmt: skip


def exp_floats(rx: float, ry: float, rz: float) -> Quat:
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        return (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), s * rx, s * ry, s * rz)


def mul_floats(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    w = aw * bw - ax * bx - ay * by - az * bz
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


def quat_to_rot(q: FloatArray) -> FloatArray:
    """(3, 3) rotation matrix of the unit quaternion q = (w, x, y, z)."""
    w, x, y, z = q.tolist()
    return np.array(rot_floats(w, x, y, z)).reshape(3, 3)


def quat_exp(rotvec: FloatArray) -> FloatArray:
    """Exp(r): the unit quaternion of a rotation by |r| rad about r."""
    rx, ry, rz = rotvec.tolist()
    return np.array(exp_floats(rx, ry, rz))


def quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    """The Hamilton product a ⊗ b, renormalised."""
    aw, ax, ay, az = a.tolist()
    bw, bx, by, bz = b.tolist()
    return np.array(mul_floats((aw, ax, ay, az), (bw, bx, by, bz)))


def quat_from_yaw(yaw_rad: float) -> FloatArray:
    """A level attitude heading yaw_rad counter-clockwise from east."""
    return np.array(exp_floats(0.0, 0.0, yaw_rad))


def skew(v: FloatArray) -> FloatArray:
    """[v]×, so that [v]× u = v × u."""
    x, y, z = v.tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
