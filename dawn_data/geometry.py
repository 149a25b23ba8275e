"""Shared geometry: quaternions, headings, ego-frame transforms, boxes, geodesy, causal derivatives.

Conventions. Global frames are right-handed with z up; a heading (yaw) is counter-clockwise about z
from the global x axis. The ego frame has x forward and y left. Quaternions carry their component
order in the function name, because the corpora disagree: nuScenes and NAVSIM / OpenScene store
(w, x, y, z), ROS and Foxglove (x, y, z, w). Every function accepts a single value or an array
with the components (or matrix) in the last axes, and normalises quaternions before use.

Causal derivatives (`causal_derivative`) differentiate a sampled signal at each sample from that
sample and earlier ones only, so that a value at time t never looks at a sample after t.
"""

from __future__ import annotations

import math

import numpy as np

ArrayLike = float | list | tuple | np.ndarray
WGS84_A, WGS84_E2 = 6378137.0, 6.69437999014e-3  # semi-major axis (m), first eccentricity squared


# ---------------------------------------------------------------------------------------------
# Angles


def wrap_angle(a: ArrayLike) -> np.ndarray | float:
    """Angle(s) wrapped to (-pi, pi] (a float for a scalar)."""
    out = np.pi - (np.pi - np.asarray(a, dtype=np.float64)) % (2 * np.pi)
    return float(out) if out.ndim == 0 else out


# ---------------------------------------------------------------------------------------------
# Quaternions


def _unit(q: ArrayLike) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"a quaternion has 4 components, got shape {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n <= 1e-12):
        raise ValueError("quaternion has zero length")
    return q / n


def xyzw_from_wxyz(q: ArrayLike) -> np.ndarray:
    """(w, x, y, z) -> (x, y, z, w)."""
    return np.roll(np.asarray(q, dtype=np.float64), -1, axis=-1)


def wxyz_from_xyzw(q: ArrayLike) -> np.ndarray:
    """(x, y, z, w) -> (w, x, y, z)."""
    return np.roll(np.asarray(q, dtype=np.float64), 1, axis=-1)


def quaternion_wxyz_to_matrix(q: ArrayLike) -> np.ndarray:
    """(..., 3, 3) rotation matrix of (w, x, y, z) quaternion(s)."""
    w, x, y, z = np.moveaxis(_unit(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quaternion_xyzw_to_matrix(q: ArrayLike) -> np.ndarray:
    """(..., 3, 3) rotation matrix of (x, y, z, w) quaternion(s)."""
    return quaternion_wxyz_to_matrix(wxyz_from_xyzw(q))


def quaternion_wxyz_yaw(q: ArrayLike) -> np.ndarray | float:
    """Heading about z (rad) of (w, x, y, z) quaternion(s): the direction of the rotated x axis."""
    w, x, y, z = np.moveaxis(_unit(q), -1, 0)
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return float(yaw) if np.ndim(yaw) == 0 else yaw


def quaternion_xyzw_yaw(q: ArrayLike) -> np.ndarray | float:
    """Heading about z (rad) of (x, y, z, w) quaternion(s)."""
    return quaternion_wxyz_yaw(wxyz_from_xyzw(q))


def matrix_to_quaternion_wxyz(R: ArrayLike) -> np.ndarray:
    """(w, x, y, z) unit quaternion(s) with w >= 0 of (..., 3, 3) rotation matrices.

    Shepperd's method: the largest of the four squared components is computed from the diagonal
    and the others from off-diagonal sums, which keeps every branch well conditioned.
    """
    m = np.asarray(R, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"a rotation matrix is 3x3, got shape {m.shape}")
    flat = m.reshape(-1, 3, 3)
    out = np.empty((len(flat), 4))
    for i, r in enumerate(flat):
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        k = int(np.argmax([tr, r[0, 0], r[1, 1], r[2, 2]]))
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + tr)
            q = (s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
        elif k == 1:
            s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            q = ((r[2, 1] - r[1, 2]) / s, s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s)
        elif k == 2:
            s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            q = ((r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s)
        else:
            s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            q = ((r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4)
        q = np.asarray(q) / np.linalg.norm(q)
        out[i] = q if q[0] >= 0 else -q
    return out.reshape(m.shape[:-2] + (4,))


def matrix_to_quaternion_xyzw(R: ArrayLike) -> np.ndarray:
    """(x, y, z, w) unit quaternion(s) with w >= 0 of (..., 3, 3) rotation matrices."""
    return xyzw_from_wxyz(matrix_to_quaternion_wxyz(R))


def yaw_to_quaternion_wxyz(yaw: ArrayLike) -> np.ndarray:
    """(w, x, y, z) of rotation(s) by `yaw` about z."""
    h = np.asarray(yaw, dtype=np.float64) / 2.0
    zero = np.zeros_like(h)
    return np.stack([np.cos(h), zero, zero, np.sin(h)], -1)


def yaw_to_quaternion_xyzw(yaw: ArrayLike) -> np.ndarray:
    """(x, y, z, w) of rotation(s) by `yaw` about z."""
    return xyzw_from_wxyz(yaw_to_quaternion_wxyz(yaw))


# ---------------------------------------------------------------------------------------------
# Rotation matrices and rigid transforms


def yaw_matrix(yaw: ArrayLike) -> np.ndarray:
    """(..., 3, 3) rotation(s) by `yaw` about z."""
    c, s = np.cos(np.asarray(yaw, dtype=np.float64)), np.sin(np.asarray(yaw, dtype=np.float64))
    zero, one = np.zeros_like(c), np.ones_like(c)
    return np.stack(
        [np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1), np.stack([zero, zero, one], -1)], -2
    )


def matrix_yaw(R: ArrayLike) -> np.ndarray | float:
    """Heading about z (rad) of (..., 3, 3) rotation(s): the direction of the rotated x axis."""
    m = np.asarray(R, dtype=np.float64)
    yaw = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return float(yaw) if np.ndim(yaw) == 0 else yaw


def matrix_to_euler_zyx(R: ArrayLike) -> list[float]:
    """[roll, pitch, yaw] of R = Rz(yaw) Ry(pitch) Rx(roll) (intrinsic z-y'-x'')."""
    m = np.asarray(R, dtype=np.float64)
    return [
        math.atan2(m[2, 1], m[2, 2]),
        math.asin(max(-1.0, min(1.0, -m[2, 0]))),
        math.atan2(m[1, 0], m[0, 0]),
    ]


def transform_matrix(rotation: ArrayLike, translation: ArrayLike) -> np.ndarray:
    """(4, 4) homogeneous transform from a (3, 3) rotation and a (3,) translation."""
    m = np.eye(4)
    m[:3, :3] = np.asarray(rotation, dtype=np.float64)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


# ---------------------------------------------------------------------------------------------
# Ego frames (2D)


def rotate_to_ego(vx: ArrayLike, vy: ArrayLike, yaw: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Global-frame vector components -> the ego frame of heading `yaw` (x forward, y left)."""
    c, s = np.cos(yaw), np.sin(yaw)
    vx, vy = np.asarray(vx, dtype=np.float64), np.asarray(vy, dtype=np.float64)
    return c * vx + s * vy, -s * vx + c * vy


def rotate_from_ego(vx: ArrayLike, vy: ArrayLike, yaw: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame vector components (heading `yaw`) -> the global frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    vx, vy = np.asarray(vx, dtype=np.float64), np.asarray(vy, dtype=np.float64)
    return c * vx - s * vy, s * vx + c * vy


def to_ego_frame(
    x: ArrayLike, y: ArrayLike, ox: ArrayLike, oy: ArrayLike, oyaw: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Global points -> the ego frame at pose (ox, oy, oyaw): x forward, y left."""
    return rotate_to_ego(np.asarray(x) - ox, np.asarray(y) - oy, oyaw)


def from_ego_frame(
    x: ArrayLike, y: ArrayLike, ox: ArrayLike, oy: ArrayLike, oyaw: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Points in the ego frame at pose (ox, oy, oyaw) -> the global frame."""
    gx, gy = rotate_from_ego(x, y, oyaw)
    return gx + ox, gy + oy


def poses_in_frame(
    x: ArrayLike, y: ArrayLike, yaw: ArrayLike, ox: float, oy: float, oyaw: float
) -> np.ndarray:
    """Global poses -> (N, 3) (x forward, y left, yaw) in the ego frame of pose (ox, oy, oyaw)."""
    lx, ly = to_ego_frame(x, y, ox, oy, oyaw)
    return np.stack([lx, ly, wrap_angle(np.asarray(yaw) - oyaw)], axis=-1)


# ---------------------------------------------------------------------------------------------
# Boxes


def box_corners(
    x: ArrayLike, y: ArrayLike, yaw: ArrayLike, length: ArrayLike, width: ArrayLike
) -> np.ndarray:
    """Oriented box footprints (broadcasting) -> (..., 4, 2) corners: front-left, rear-left,
    rear-right, front-right (counter-clockwise, as NAVSIM's BBCoordsIndex orders them)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = np.asarray(length, dtype=np.float64) / 2.0, np.asarray(width, dtype=np.float64) / 2.0
    lon = np.stack(np.broadcast_arrays(hl, -hl, -hl, hl), axis=-1)  # (..., 4)
    lat = np.stack(np.broadcast_arrays(hw, hw, -hw, -hw), axis=-1)
    cx = np.asarray(x, dtype=np.float64)[..., None] + c[..., None] * lon - s[..., None] * lat
    cy = np.asarray(y, dtype=np.float64)[..., None] + s[..., None] * lon + c[..., None] * lat
    return np.stack(np.broadcast_arrays(cx, cy), axis=-1)


# ---------------------------------------------------------------------------------------------
# Geodesy (WGS84)


def geodetic_to_ecef(lat: float, lon: float, alt: float = 0.0) -> np.ndarray:
    """(3,) Earth-centred Earth-fixed position (m) of geodetic latitude, longitude (rad), altitude (m)."""
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * math.sin(lat) ** 2)
    return np.array(
        [
            (n + alt) * math.cos(lat) * math.cos(lon),
            (n + alt) * math.cos(lat) * math.sin(lon),
            (n * (1.0 - WGS84_E2) + alt) * math.sin(lat),
        ]
    )


def ecef_to_geodetic(p: ArrayLike) -> tuple[float, float]:
    """Geodetic latitude and longitude (rad) of an ECEF point, by fixed-point iteration."""
    x, y, z = (float(v) for v in p)
    lon, r = math.atan2(y, x), math.hypot(x, y)
    if r < 1.0:
        raise ValueError("ECEF point on the polar axis")
    lat = math.atan2(z, r * (1.0 - WGS84_E2))
    for _ in range(6):
        # N + h = r / cos(lat), so r (1 - e2 N / (N + h)) = r - e2 N cos(lat)
        n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * math.sin(lat) ** 2)
        lat = math.atan2(z, r - WGS84_E2 * n * math.cos(lat))
    return lat, lon


def ecef_from_ned(lat: float, lon: float) -> np.ndarray:
    """(3, 3) rotation taking north-east-down vectors at geodetic (lat, lon) (rad) to ECEF."""
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-sl * co, -so, -cl * co], [-sl * so, co, -cl * so], [cl, 0.0, -sl]])


# ---------------------------------------------------------------------------------------------
# Causal derivatives


def _lagrange_weights(nodes: np.ndarray) -> np.ndarray:
    """(N, m + 1) weights w with sum_k w_k f(nodes_k) = p'(nodes_0), p the polynomial through the nodes.

    `nodes` is (N, m + 1), row-wise distinct; the derivative is taken at the first node.
    """
    m = nodes.shape[1]
    x0 = nodes[:, 0]
    w = np.zeros_like(nodes)
    for k in range(m):
        if k == 0:
            w[:, 0] = sum(1.0 / (x0 - nodes[:, j]) for j in range(1, m))
            continue
        num = np.ones_like(x0)
        den = np.ones_like(x0)
        for j in range(m):
            if j != k:
                den = den * (nodes[:, k] - nodes[:, j])
                if j != 0:
                    num = num * (x0 - nodes[:, j])
        w[:, k] = num / den
    return w


def causal_derivative(t: ArrayLike, values: ArrayLike, order: int = 2, min_step: float = 0.0) -> np.ndarray:
    """d values / dt at every sample, from that sample and up to `order` earlier ones.

    `t` (N,) strictly increasing seconds; `values` (N,) or (N, D). At sample i the derivative is
    that of the polynomial through sample i and its predecessors, each predecessor the latest
    sample at least `min_step` seconds before the one after it (so that near-coincident samples
    of several sensors do not divide noise by a tiny interval). With fewer predecessors than
    `order` the polynomial has the lower degree that the past allows; a predecessor that is not
    finite ends the chain. A sample with no usable predecessor (the first) gives NaN. Nothing
    after sample i is read, so the result for the first k samples is the same whatever follows.
    """
    t = np.asarray(t, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    squeeze = v.ndim == 1
    v2 = v.reshape(len(t), -1)
    n = len(t)
    if n and np.any(np.diff(t) <= 0):
        raise ValueError("causal_derivative needs strictly increasing times")
    if order < 1:
        raise ValueError(f"order must be at least 1, got {order}")
    out = np.full(v2.shape, np.nan)
    if n < 2:
        return out[:, 0] if squeeze else out
    idx = np.arange(n)
    # predecessor of each sample: the latest one at least min_step earlier (-1: none)
    prev = np.searchsorted(t, t - min_step, side="right") - 1
    prev = np.minimum(prev, idx - 1)
    finite = np.all(np.isfinite(v2), axis=1)
    chain = [idx]
    usable = [finite]
    for _ in range(order):
        last = chain[-1]
        nxt = np.where(last >= 0, prev[np.maximum(last, 0)], -1)
        nxt = np.where(usable[-1], nxt, -1)
        chain.append(nxt)
        usable.append(usable[-1] & (nxt >= 0) & finite[np.maximum(nxt, 0)])
    # degree per sample: the number of usable predecessors
    degree = np.sum(np.stack(usable[1:]), axis=0)
    for m in range(1, order + 1):
        rows = np.flatnonzero(degree == m)
        if not len(rows):
            continue
        nodes_idx = np.stack([c[rows] for c in chain[: m + 1]], axis=1)  # (R, m + 1)
        w = _lagrange_weights(t[nodes_idx])  # (R, m + 1)
        out[rows] = np.einsum("rk,rkd->rd", w, v2[nodes_idx])
    return out[:, 0] if squeeze else out
