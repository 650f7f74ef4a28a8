"""The project's one pose convention, and adapters from every dataset or library convention.

A `Pose` is where the camera is and how it is turned, in the scene's world frame:

* ``t``: the camera centre in world coordinates (metres).
* ``q``: unit quaternion, **wxyz**, of the camera-to-world rotation ``R_wc`` (it maps a direction in
  camera axes to world axes). Camera axes are OpenCV/COLMAP: x right, y down, z forward.
* ``q`` is kept on the ``w >= 0`` hemisphere so that ``q`` and ``-q`` (the same rotation) have one form.

Everything else (COLMAP ``cam_from_world``, 7-Scenes camera-to-world 4x4, Cambridge centre + world-to-camera
WPQR, 4Seasons xyzw) is converted at the edge with the functions below. See docs/conventions.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


def canonical_quaternion(q_wxyz: np.ndarray) -> np.ndarray:
    """Normalise and move to the w >= 0 hemisphere (works on [..., 4])."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def _rotation_from_wxyz(q_wxyz: np.ndarray) -> Rotation:
    q = np.asarray(q_wxyz, dtype=np.float64)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]])


def _wxyz_from_rotation(rotation: Rotation) -> np.ndarray:
    return canonical_quaternion(rotation.as_quat()[..., [3, 0, 1, 2]])


@dataclass(frozen=True)
class Pose:
    """Camera centre ``t`` (world, m) and camera-to-world rotation ``q`` (wxyz, w >= 0)."""

    t: np.ndarray
    q: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "t", np.asarray(self.t, dtype=np.float64).reshape(3))
        object.__setattr__(self, "q", canonical_quaternion(np.asarray(self.q).reshape(4)))

    # --- rotation views -------------------------------------------------------------------------
    @property
    def R_wc(self) -> np.ndarray:
        """Camera-to-world rotation matrix."""
        return _rotation_from_wxyz(self.q).as_matrix()

    def to_vector(self) -> np.ndarray:
        """[tx, ty, tz, qw, qx, qy, qz]: the APR's regression target."""
        return np.concatenate([self.t, self.q])

    @classmethod
    def from_vector(cls, v: np.ndarray) -> Pose:
        v = np.asarray(v, dtype=np.float64)
        return cls(v[:3], v[3:7])

    # --- 4x4 camera-to-world (7-Scenes, our synthetic data) -------------------------------------
    @classmethod
    def from_cam_to_world(cls, T_wc: np.ndarray) -> Pose:
        T = np.asarray(T_wc, dtype=np.float64)
        return cls(T[:3, 3], _wxyz_from_rotation(Rotation.from_matrix(T[:3, :3])))

    def to_cam_to_world(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R_wc
        T[:3, 3] = self.t
        return T

    # --- world-to-camera (COLMAP, kapture) ------------------------------------------------------
    @classmethod
    def from_world_to_cam(cls, q_cw_wxyz: np.ndarray, t_cw: np.ndarray) -> Pose:
        """From a world-to-camera rotation (wxyz) and translation: x_cam = R_cw x_world + t_cw."""
        R_cw = _rotation_from_wxyz(q_cw_wxyz)
        R_wc = R_cw.inv()
        centre = -R_wc.apply(np.asarray(t_cw, dtype=np.float64))
        return cls(centre, _wxyz_from_rotation(R_wc))

    def to_world_to_cam(self) -> tuple[np.ndarray, np.ndarray]:
        """(q_cw wxyz, t_cw) with x_cam = R_cw x_world + t_cw."""
        R_cw = _rotation_from_wxyz(self.q).inv()
        return _wxyz_from_rotation(R_cw), -R_cw.apply(self.t)

    def world_to_cam_matrix(self) -> np.ndarray:
        """3x4 [R_cw | t_cw], the projection's extrinsics."""
        q_cw, t_cw = self.to_world_to_cam()
        return np.hstack([_rotation_from_wxyz(q_cw).as_matrix(), t_cw[:, None]])

    # --- Cambridge Landmarks: centre XYZ + world-to-camera WPQR ---------------------------------
    @classmethod
    def from_cambridge(cls, xyz: np.ndarray, wpqr: np.ndarray) -> Pose:
        R_wc = _rotation_from_wxyz(wpqr).inv()
        return cls(xyz, _wxyz_from_rotation(R_wc))

    def to_cambridge(self) -> tuple[np.ndarray, np.ndarray]:
        return self.t.copy(), _wxyz_from_rotation(_rotation_from_wxyz(self.q).inv())

    # --- 4Seasons / TUM: translation + xyzw quaternion of camera-to-world -----------------------
    @classmethod
    def from_tum(cls, t: np.ndarray, q_xyzw: np.ndarray) -> Pose:
        """TUM and 4Seasons lines store the camera-to-world pose as t + quaternion in xyzw order."""
        q = np.asarray(q_xyzw, dtype=np.float64)
        return cls(t, q[[3, 0, 1, 2]])

    def to_tum(self) -> tuple[np.ndarray, np.ndarray]:
        return self.t.copy(), self.q[[1, 2, 3, 0]]

    # --- pycolmap -------------------------------------------------------------------------------
    @classmethod
    def from_colmap(cls, cam_from_world) -> Pose:  # pycolmap.Rigid3d
        """pycolmap's Rigid3d stores its quaternion as xyzw."""
        q_xyzw = np.asarray(cam_from_world.rotation.quat, dtype=np.float64)
        return cls.from_world_to_cam(q_xyzw[[3, 0, 1, 2]], np.asarray(cam_from_world.translation))

    def to_colmap(self):
        import pycolmap  # server-side only; the client never calls this

        q_cw, t_cw = self.to_world_to_cam()
        return pycolmap.Rigid3d(pycolmap.Rotation3d(q_cw[[1, 2, 3, 0]]), t_cw)


def position_error(a: Pose | np.ndarray, b: Pose | np.ndarray) -> np.ndarray:
    """Distance between camera centres (m). Accepts Poses or [..., >=3] arrays of centres."""
    ta = a.t if isinstance(a, Pose) else np.asarray(a)[..., :3]
    tb = b.t if isinstance(b, Pose) else np.asarray(b)[..., :3]
    return np.linalg.norm(ta - tb, axis=-1)


def rotation_error_deg(a: Pose | np.ndarray, b: Pose | np.ndarray) -> np.ndarray:
    """Angle of the relative rotation, 2*acos|<q, q*>| in degrees. Arrays are [..., 4] wxyz quaternions."""
    qa = a.q if isinstance(a, Pose) else np.asarray(a)
    qb = b.q if isinstance(b, Pose) else np.asarray(b)
    qa = qa / np.linalg.norm(qa, axis=-1, keepdims=True)
    qb = qb / np.linalg.norm(qb, axis=-1, keepdims=True)
    dot = np.clip(np.abs(np.sum(qa * qb, axis=-1)), 0.0, 1.0)
    return np.degrees(2.0 * np.arccos(dot))


def camera_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def project(pose: Pose, K: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (in K's convention; ours puts pixel centres at +0.5) and depths of world points."""
    P = pose.world_to_cam_matrix()
    x_cam = points_world @ P[:, :3].T + P[:, 3]
    uv = x_cam @ K.T
    return uv[:, :2] / uv[:, 2:3], x_cam[:, 2]
