"""Comparing an estimated camera rig (SfM) with a reference one, up to a similarity.

SfM fixes neither the world frame nor the scale, so the estimated camera centres are first aligned
to the reference centres by the least-squares similarity ``X_ref = s R X_est + t`` (Umeyama, IEEE
PAMI 1991: SVD of the centred cross-covariance, with the reflection fix). Errors are then measured in
the reference frame: each camera's rotation error is the angle of ``R_ref R_est_aligned^T`` and its
centre error the distance of its aligned centre to the reference one.

>>> import numpy as np
>>> A = np.random.default_rng(0).normal(size=(10, 3))
>>> s, R, t = umeyama(A, 2.0 * A + 1.0)
>>> round(s, 9), np.allclose(R, np.eye(3)), np.allclose(t, 1.0)
(2.0, True, True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocha_mvs.errors import MochaInputError

__all__ = ["umeyama", "RigErrors", "rig_errors", "rotation_angle", "apply_similarity_to_cam_T_world"]


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity (s, R, t) minimising ``sum |dst_i - (s R src_i + t)|^2``.

    Args:
        src, dst: N x 3 corresponding points, N >= 3 and not collinear.

    Returns:
        scale s > 0, 3 x 3 rotation R (det +1), 3 translation t.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise MochaInputError(f"umeyama: expected two N x 3 arrays with N >= 3, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    var_s = (a**2).sum() / len(a)
    if var_s <= 0:
        raise MochaInputError("umeyama: the source points are all the same")
    U, D, Vt = np.linalg.svd(b.T @ a / len(a))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s)
    return s, R, mu_d - s * R @ mu_s


def apply_similarity_to_cam_T_world(cam_T_world: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4 x 4 world-to-camera of the same camera in the world ``X' = s R X + t`` (its unit times s).

    The camera frame is rescaled with the world, so depths and translations come out in the new unit.
    """
    Rc, tc = cam_T_world[:3, :3], cam_T_world[:3, 3]
    out = np.eye(4)
    out[:3, :3] = Rc @ R.T
    out[:3, 3] = s * tc - out[:3, :3] @ t
    return out


@dataclass(frozen=True)
class RigErrors:
    """Per-camera errors after the similarity alignment (reference units and degrees)."""

    scale: float
    rotation_deg: np.ndarray
    centre: np.ndarray
    rig_radius: float

    @property
    def median_rotation_deg(self) -> float:
        return float(np.median(self.rotation_deg))

    @property
    def median_centre(self) -> float:
        return float(np.median(self.centre))

    @property
    def median_centre_relative(self) -> float:
        """Median centre error as a fraction of the rig radius."""
        return self.median_centre / self.rig_radius


def rig_errors(est_cam_T_world: np.ndarray, ref_cam_T_world: np.ndarray) -> RigErrors:
    """Align the estimated rig to the reference one by its centres, then measure each camera.

    Args:
        est_cam_T_world, ref_cam_T_world: V x 4 x 4 world-to-camera of the same V cameras, in order.

    Returns:
        :class:`RigErrors`; ``rig_radius`` is the median distance of the reference centres from the
        point nearest to all optical axes (the object the rig looks at), in reference units.
    """
    est = np.asarray(est_cam_T_world, dtype=np.float64)
    ref = np.asarray(ref_cam_T_world, dtype=np.float64)
    if est.shape != ref.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise MochaInputError(f"rig errors: expected two V x 4 x 4 arrays, got {est.shape} and {ref.shape}")

    def centres(T):
        return -np.einsum("vji,vj->vi", T[:, :3, :3], T[:, :3, 3])

    c_est, c_ref = centres(est), centres(ref)
    s, R, t = umeyama(c_est, c_ref)
    aligned_R = est[:, :3, :3] @ R.T
    rel = np.einsum("vij,vkj->vik", ref[:, :3, :3], aligned_R)
    centre_err = np.linalg.norm((s * c_est @ R.T + t) - c_ref, axis=1)
    # The point nearest to all optical axes (least squares): sum (I - a a^T) (x - c) = 0.
    axes = ref[:, 2, :3]
    P = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    target = np.linalg.lstsq(P.sum(0), np.einsum("vij,vj->i", P, c_ref), rcond=None)[0]
    radius = float(np.median(np.linalg.norm(c_ref - target, axis=1)))
    return RigErrors(scale=s, rotation_deg=np.degrees(rotation_angle(rel)), centre=centre_err, rig_radius=radius)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """The angle (radians, in [0, pi]) of each ``... x 3 x 3`` rotation.

    ``atan2(|R - R^T| / (2 sqrt 2), (tr R - 1) / 2)``: sine and cosine of the angle, so it is exact to
    a few ulps at every angle. ``arccos((tr R - 1) / 2)`` alone loses half the digits near 0: a trace
    off by one ulp (2.2e-16) reads as sqrt(2 * 2.2e-16) = 2.1e-8 rad = 1.2e-6 degrees, which is where a
    rig that is exact up to rounding landed on some CPUs.

    >>> c, s = np.cos(1e-9), np.sin(1e-9)
    >>> float(rotation_angle(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])))
    1e-09
    """
    R = np.asarray(R, dtype=np.float64)
    skew = R - np.swapaxes(R, -1, -2)
    sin = np.sqrt((skew**2).sum(axis=(-2, -1)) / 8.0)  # |axis sin| of the three off-diagonal pairs
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arctan2(sin, cos)
