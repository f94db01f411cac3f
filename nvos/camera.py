"""OpenCV pinhole cameras and plane-induced homographies.

Convention:
    ``x_cam = R x_world + t`` (``R``, ``t`` = cam_from_world); camera axes x right, y down,
    z forward. Intrinsics ``K`` in pixels with pixel centres at integer coordinates: pixel
    (row v, column u) is the point ``(u, v)``; its ray is ``K⁻¹ (u, v, 1)``. Images are
    ``(height, width)`` arrays indexed ``[v, u]``. All geometry is float64 numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: intrinsics, cam_from_world pose and image size.

    Attributes:
        K: (3, 3) intrinsics in pixels.
        R: (3, 3) rotation, world -> camera.
        t: (3,) translation, world -> camera.
        width, height: image size in pixels.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        R = np.asarray(self.R, dtype=np.float64)
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        if K.shape != (3, 3) or R.shape != (3, 3) or t.shape != (3,):
            raise ValueError(f"camera needs K (3, 3), R (3, 3), t (3,), got {K.shape}, {R.shape}, {t.shape}")
        if not (np.isfinite(K).all() and np.isfinite(R).all() and np.isfinite(t).all()):
            raise ValueError("camera K, R and t must be finite")
        if abs(np.linalg.det(R) - 1) > 1e-4 or not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
            raise ValueError(f"camera R must be a rotation (orthonormal, det +1), got det {np.linalg.det(R):.6f}")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"camera focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def size(self) -> tuple[int, int]:
        """(height, width)."""
        return self.height, self.width

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``-Rᵀ t``."""
        return -self.R.T @ self.t

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 3) camera-frame points."""
        return np.asarray(points_world, dtype=np.float64) @ self.R.T + self.t

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points.

        Args:
            points_world: (N, 3).

        Returns:
            pixels (N, 2) as (u, v) = (column, row), and depth (N,) = camera-frame z.
        """
        cam = self.to_camera(points_world)
        z = cam[:, 2]
        uvw = cam @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = uvw[:, :2] / z[:, None]
        return pixels, z

    def unproject(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """World points at camera-frame depth ``depth`` behind pixels ``(u, v)``.

        Args:
            pixels: (N, 2) as (u, v).
            depth: (N,) camera-frame z.

        Returns:
            (N, 3) world points.
        """
        pixels = np.asarray(pixels, dtype=np.float64)
        rays = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=1) @ np.linalg.inv(self.K).T
        cam = rays * np.asarray(depth, dtype=np.float64).reshape(-1, 1)
        return (cam - self.t) @ self.R  # R^T (x_cam - t)

    def scaled(self, factor: float) -> Camera:
        """The camera of the image resized by ``factor`` (pixel centres stay at integers).

        A pixel centre ``u`` maps to ``factor (u + 0.5) − 0.5``.
        """
        S = np.array([[factor, 0, 0.5 * factor - 0.5], [0, factor, 0.5 * factor - 0.5], [0, 0, 1]])
        return Camera(S @ self.K, self.R, self.t, round(self.width * factor), round(self.height * factor))

    def same_as(self, other: Camera) -> bool:
        """Whether ``other`` is this camera (same image size, intrinsics and pose, to rounding)."""
        return (other.size == self.size and np.allclose(other.K, self.K) and np.allclose(other.R, self.R)
                and np.allclose(other.t, self.t))

    def padded(self, offset: int) -> Camera:
        """The same camera with the image grown by ``offset`` pixels on every side."""
        K = self.K.copy()
        K[0, 2] += offset
        K[1, 2] += offset
        return Camera(K, self.R, self.t, self.width + 2 * offset, self.height + 2 * offset)


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, -1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) of a camera at ``center`` looking at ``target``.

    ``up`` is the world direction that appears up in the image (image y points down).
    """
    center = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - center
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, dtype=np.float64), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def plane_homography(ref: Camera, src: Camera, depths: np.ndarray) -> np.ndarray:
    """Homographies from reference pixels to source pixels, one per fronto-parallel plane.

    For the plane ``z = depth`` in the reference camera (normal ``n = (0, 0, 1)``):
    ``H_src_from_ref = K_src (R_rel + t_rel nᵀ / z) K_ref⁻¹``, ``R_rel = R_src R_refᵀ``,
    ``t_rel = t_src − R_rel t_ref``.

    Args:
        ref, src: cameras.
        depths: (D,) plane depths in the reference camera, positive.

    Returns:
        (D, 3, 3) float64.
    """
    depths = np.asarray(depths, dtype=np.float64).reshape(-1)
    if (depths <= 0).any():
        raise ValueError("plane depths must be positive")
    R_rel = src.R @ ref.R.T
    t_rel = src.t - R_rel @ ref.t
    n = np.array([0.0, 0.0, 1.0])
    K_ref_inv = np.linalg.inv(ref.K)
    planes = R_rel[None] + (t_rel[None, :, None] * n[None, None, :]) / depths[:, None, None]
    return src.K[None] @ planes @ K_ref_inv[None]


def by_distance(cameras: list[Camera], center: np.ndarray) -> list[int]:
    """Indices of ``cameras`` ordered by the distance of their centres to ``center`` (ties: by index)."""
    return sorted(range(len(cameras)), key=lambda i: float(np.linalg.norm(cameras[i].center - center)))


def nearest_views(cameras: list[Camera], index: int, k: int) -> list[int]:
    """Indices of the ``k`` cameras nearest camera ``index`` by centre distance (itself excluded)."""
    return [i for i in by_distance(cameras, cameras[index].center) if i != index][:k]
