"""Hybrid Equi-angular Cubemap (HEC, 360Lib ``THybridEquiAngularCubeMap``) geometry of the side faces.

Faces left to right ``[front(+x), right(-y), back(-x), left(+y)]`` in the pose frame (x forward, y left,
z up), each a 90-degree camera (r right, d down, f forward), so columns wrap; directions > 45 deg off the
horizon are invalid. Cube coordinates ``u = p.r / p.f``, ``v = p.d / p.f``; HEC ``u' = (4/pi) atan(u)``,
``v'``: :func:`hec_vertical`; ``hec=False``: the plain cube. Column (u' + 1) W/2 - 0.5 + face * W."""

from __future__ import annotations

import numpy as np

FACE_NAMES: tuple[str, ...] = ("front", "right", "back", "left")
N_FACES = len(FACE_NAMES)

# Rows: r, d, f of each face in the local frame (x forward, y left, z up); order as FACE_NAMES.
_FACE_AXES = np.array(
    [
        [[0, -1, 0], [0, 0, -1], [1, 0, 0]],  # front
        [[-1, 0, 0], [0, 0, -1], [0, -1, 0]],  # right
        [[0, 1, 0], [0, 0, -1], [-1, 0, 0]],  # back
        [[1, 0, 0], [0, 0, -1], [0, 1, 0]],  # left
    ],
    dtype=np.float64,
)


def face_rotation(face: int | str) -> np.ndarray:
    """R_local_face (3x3): face-camera (x right, y down, z forward) to the local frame."""
    index = FACE_NAMES.index(face) if isinstance(face, str) else int(face)
    if not 0 <= index < N_FACES:
        raise ValueError(f"face must be one of {FACE_NAMES} or 0..{N_FACES - 1}, got {face!r}")
    return _FACE_AXES[index].T.copy()


def hec_forward(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cube-face (u, v) in [-1, 1] -> HEC (u', v') in [-1, 1] (360Lib THybridEquiAngularCubeMap)."""
    u_ = (4.0 / np.pi) * np.arctan(np.asarray(u))
    return u_, hec_vertical(u_, np.asarray(v))


def hec_vertical(u_: np.ndarray, v: np.ndarray) -> np.ndarray:
    """HEC v' of warped u' and cube v: 360Lib's root, rationalized (no eps branch for t -> 0); in place."""
    # 360Lib: t = 0.4 v (u'^2 - 1), v' = (1 - sqrt(1 - 4t(v - t))) / 2t = 2(v - t) / (1 + sqrt(1 - 4t(v - t)))
    t = u_ * u_
    t *= 0.4
    t -= 0.4
    t *= v
    a = v - t
    q = t * a
    q *= -4.0
    q += 1.0
    np.maximum(q, 0.0, out=q)  # >= 0 on the face (|v| <= 1); clamps rounding at the corners
    np.sqrt(q, out=q)
    q += 1.0
    a *= 2.0
    a /= q
    return a


def hec_inverse(u_: np.ndarray, v_: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """HEC (u', v') -> cube-face (u, v); the exact inverse of :func:`hec_forward`."""
    u_ = np.asarray(u_)
    v_ = np.asarray(v_)
    u = np.tan(0.25 * np.pi * u_)
    v = v_ / (1.0 + 0.4 * (1.0 - u_ * u_) * (1.0 - v_ * v_))
    return u, v


def face_focal_px(face_px: int, hec: bool = True) -> float:
    """Pixels per radian at a face's centre column: 2W/pi for HEC (equi-angular), W/2 for the cube."""
    return 2.0 * face_px / np.pi if hec else face_px / 2.0


def directions_to_face_uv(dirs_local: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(face, u, v, forward = p.f)`` of (N, 3) local directions, face by face (the tested reference)."""
    x = dirs_local[:, 0]
    y = dirs_local[:, 1]
    z = dirs_local[:, 2]
    x_major = np.abs(x) >= np.abs(y)
    # front: x>0, back: x<0 (x-major); right: y<0, left: y>0 (y-major).
    face = np.where(x_major, np.where(x >= 0, 0, 2), np.where(y < 0, 1, 3))
    forward = np.where(x_major, np.abs(x), np.abs(y))
    right = np.where(x_major, -y * np.sign(x), x * np.sign(y))
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_forward = 1.0 / forward
    return face, right * inv_forward, -z * inv_forward, forward


def directions_to_panorama_pixels(
    dirs_local: np.ndarray, face_px: int, hec: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(x, y, valid)`` panorama pixels of (N, 3) local directions: x in [-0.5, 4W - 0.5) (wraps), y in
    [-0.5, W - 0.5], pixel centres at integers; invalid: top/bottom faces and the zero vector."""
    dirs_local = np.asarray(dirs_local)
    if dirs_local.ndim != 2 or dirs_local.shape[1] != 3:
        raise ValueError(f"dirs_local must be (N, 3), got {dirs_local.shape}")
    return components_to_panorama_pixels(dirs_local[:, 0], dirs_local[:, 1], dirs_local[:, 2], face_px, hec)


def components_to_panorama_pixels(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, face_px: int, hec: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    forward = np.maximum(np.abs(x), np.abs(y))
    valid = (forward > 0) & (np.abs(z) <= forward)
    with np.errstate(divide="ignore", invalid="ignore"):
        col, row = side_face_pixels(x, y, z, face_px, hec, forward)
    return col, row, valid


def side_face_pixels(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    face_px: int,
    hec: bool = True,
    forward: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Panorama (col, row) of points on a side face; ``forward`` = max(|x|, |y|) when already known."""
    # HEC's u' is the azimuth within the face: the column is linear in atan2(-y, x), no face switch per point.
    width = N_FACES * face_px
    if forward is None:
        forward = np.maximum(np.abs(x), np.abs(y))
    # Column linear in azimuth: the front face's centre (azimuth 0) at face_px/2 - 0.5, one face per 90 deg.
    col = np.arctan2(-y, x)
    col *= 2.0 * face_px / np.pi
    col += 0.5 * face_px - 0.5
    col += col.dtype.type(width) * (col < -0.5)  # now in [-0.5, width - 0.5]
    s = col + 0.5
    s *= 1.0 / face_px  # position in face units, [0, 4]
    face = np.floor(s)
    u_ = s - face
    u_ *= 2.0
    u_ -= 1.0
    w = z / forward  # = -v (the cube's v points down)
    if hec:
        w = hec_vertical(u_, w)  # odd in v, so it maps -v to -v'
    else:
        u = np.tan((0.25 * np.pi) * u_)
        col = (np.minimum(face, N_FACES - 1) + 0.5 * (u + 1.0)) * face_px - 0.5
    w *= -0.5 * face_px
    w += 0.5 * face_px - 0.5
    return col, w


def panorama_pixels_to_directions(x: np.ndarray, y: np.ndarray, face_px: int, hec: bool = True) -> np.ndarray:
    """Unit (N, 3) local directions of panorama pixels (x modulo the width); the inverse of the above."""
    x = np.mod(np.asarray(x, dtype=np.float64) + 0.5, N_FACES * face_px)  # now in [0, 4W)
    y = np.asarray(y, dtype=np.float64)
    face = np.minimum(np.floor(x / face_px).astype(np.int64), N_FACES - 1)
    u_ = (x - face * face_px) * (2.0 / face_px) - 1.0
    v_ = (y + 0.5) * (2.0 / face_px) - 1.0
    u, v = hec_inverse(u_, v_) if hec else (u_, v_)
    axes = _FACE_AXES[face]  # (N, 3 rows r/d/f, 3)
    dirs = u[:, None] * axes[:, 0] + v[:, None] * axes[:, 1] + axes[:, 2]
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
