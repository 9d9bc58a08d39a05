"""SE(3) and SO(3) helpers on numpy arrays.

All functions accept a single item or a leading batch dimension: rotations (..., 3, 3), transforms
(..., 4, 4), rotation vectors (..., 3) in radians, quaternions (..., 4) in (x, y, z, w) order.
"""

from __future__ import annotations

import numpy as np


def skew(w: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrix."""
    w = np.asarray(w, float)
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -w[..., 2], w[..., 1]
    S[..., 1, 0], S[..., 1, 2] = w[..., 2], -w[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -w[..., 1], w[..., 0]
    return S


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3), radians -> rotation matrix (..., 3, 3) (Rodrigues)."""
    w = np.asarray(w, float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) -> rotation vector (..., 3), radians; robust near 0 and pi."""
    q = matrix_to_quat_xyzw(R)
    q = np.where(q[..., 3:4] < 0, -q, q)
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1)
    ang = 2.0 * np.arctan2(s, q[..., 3])
    scale = np.where(s < 1e-12, 2.0, ang / np.where(s < 1e-12, 1.0, s))
    return v * scale[..., None]


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Geodesic angle of rotation(s) (..., 3, 3), radians in [0, pi]."""
    return np.linalg.norm(so3_log(R), axis=-1)


def pose_difference(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """How far apart two poses (4, 4) are: the distance of their origins (metres) and the angle of the
    rotation between them (degrees)."""
    dt = float(np.linalg.norm(A[:3, 3] - B[:3, 3]))
    return dt, float(np.degrees(rotation_angle(B[:3, :3].T @ A[:3, :3])))


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) -> unit quaternion (..., 4) as (x, y, z, w), w >= 0."""
    R = np.asarray(R, float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate formulas; pick the numerically best per item (Shepperd's method).
    qw = np.sqrt(np.maximum(0.0, 1.0 + tr)) / 2.0
    qx = np.sqrt(np.maximum(0.0, 1.0 + m00 - m11 - m22)) / 2.0
    qy = np.sqrt(np.maximum(0.0, 1.0 - m00 + m11 - m22)) / 2.0
    qz = np.sqrt(np.maximum(0.0, 1.0 - m00 - m11 + m22)) / 2.0
    big = np.argmax(np.stack([qx, qy, qz, qw], axis=-1), axis=-1)
    out = np.empty(R.shape[:-2] + (4,))
    r = R
    cands = [
        np.stack(
            [
                qx,
                (r[..., 0, 1] + r[..., 1, 0]) / (4 * qx + 1e-300),
                (r[..., 0, 2] + r[..., 2, 0]) / (4 * qx + 1e-300),
                (r[..., 2, 1] - r[..., 1, 2]) / (4 * qx + 1e-300),
            ],
            -1,
        ),
        np.stack(
            [
                (r[..., 0, 1] + r[..., 1, 0]) / (4 * qy + 1e-300),
                qy,
                (r[..., 1, 2] + r[..., 2, 1]) / (4 * qy + 1e-300),
                (r[..., 0, 2] - r[..., 2, 0]) / (4 * qy + 1e-300),
            ],
            -1,
        ),
        np.stack(
            [
                (r[..., 0, 2] + r[..., 2, 0]) / (4 * qz + 1e-300),
                (r[..., 1, 2] + r[..., 2, 1]) / (4 * qz + 1e-300),
                qz,
                (r[..., 1, 0] - r[..., 0, 1]) / (4 * qz + 1e-300),
            ],
            -1,
        ),
        np.stack(
            [
                (r[..., 2, 1] - r[..., 1, 2]) / (4 * qw + 1e-300),
                (r[..., 0, 2] - r[..., 2, 0]) / (4 * qw + 1e-300),
                (r[..., 1, 0] - r[..., 0, 1]) / (4 * qw + 1e-300),
                qw,
            ],
            -1,
        ),
    ]
    for i in range(4):
        sel = big == i
        out[sel] = cands[i][sel]
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    return np.where(out[..., 3:4] < 0, -out, out)


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternion (..., 4) as (x, y, z, w) -> rotation matrix (..., 3, 3); normalises the input."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) and translation (..., 3) -> transform (..., 4, 4)."""
    R = np.asarray(R, float)
    t = np.asarray(t, float)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) (..., 4, 4)."""
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_T(R, -(R @ T[..., :3, 3:4])[..., 0])


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply T (4, 4) to points (N, 3)."""
    return p @ T[:3, :3].T + T[:3, 3]


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Twist (..., 6) = (rho, omega) -> transform (..., 4, 4) (left Jacobian for translation)."""
    xi = np.asarray(xi, float)
    rho, w = xi[..., :3], xi[..., 3:]
    R = so3_exp(w)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    b = np.where(small, 0.5, (1 - np.cos(ths)) / ths**2)
    c = np.where(small, 1.0 / 6.0, (ths - np.sin(ths)) / ths**3)
    V = np.eye(3) + b * K + c * (K @ K)
    return make_T(R, (V @ rho[..., None])[..., 0])


def se3_log(T: np.ndarray) -> np.ndarray:
    """Transform (..., 4, 4) -> twist (..., 6) = (rho, omega)."""
    w = so3_log(T[..., :3, :3])
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    coef = np.where(small, 1.0 / 12.0, (1 - ths * np.sin(ths) / (2 * (1 - np.cos(ths)))) / ths**2)
    Vinv = np.eye(3) - 0.5 * K + coef * (K @ K)
    rho = (Vinv @ T[..., :3, 3:4])[..., 0]
    return np.concatenate([rho, w], axis=-1)


def slerp_R(R0: np.ndarray, R1: np.ndarray, s: np.ndarray | float) -> np.ndarray:
    """Geodesic interpolation between rotations: s=0 gives R0, s=1 gives R1."""
    d = so3_log(np.swapaxes(R0, -1, -2) @ R1)
    return R0 @ so3_exp(d * np.asarray(s, float)[..., None])


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, s: np.ndarray | float) -> np.ndarray:
    """Pose interpolation as PLUS does it: rotation by slerp, translation linearly."""
    s_arr = np.asarray(s, float)
    R = slerp_R(T0[..., :3, :3], T1[..., :3, :3], s_arr)
    t = (1 - s_arr)[..., None] * T0[..., :3, 3] + s_arr[..., None] * T1[..., :3, 3]
    return make_T(R, t)


def rot6d_from_matrix(R: np.ndarray) -> np.ndarray:
    """Continuous 6D representation (Zhou et al. 2019): the first two columns, (..., 3, 3) -> (..., 6)."""
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def matrix_from_rot6d(r: np.ndarray) -> np.ndarray:
    """(..., 6) -> rotation (..., 3, 3) by Gram-Schmidt on the two columns."""
    a1, a2 = r[..., :3], r[..., 3:6]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    a2p = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2p / np.linalg.norm(a2p, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """T_W_C of a camera at ``eye`` looking at ``target`` (camera z forward, y down, x right)."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0, 0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=-1), eye)
