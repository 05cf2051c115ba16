"""Quaternions (w, x, y, z), yaw and heading frames, for jax arrays."""

import jax.numpy as jp


def quat_mul(a, b):
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def yaw_quat(yaw):
    return jp.stack([jp.cos(yaw / 2), jp.zeros_like(yaw), jp.zeros_like(yaw), jp.sin(yaw / 2)], axis=-1)


def rotate_z(v, yaw):
    c, s = jp.cos(yaw), jp.sin(yaw)
    return jp.stack(
        [
            c * v[..., 0] - s * v[..., 1],
            s * v[..., 0] + c * v[..., 1],
            *([v[..., 2]] if v.shape[-1] == 3 else []),
        ],
        axis=-1,
    )


def quat_yaw(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def wrap_angle(a):
    return (a + jp.pi) % (2 * jp.pi) - jp.pi
