"""Transmittance along rays through an MPI, and the first voxel where it falls below γ.

Convention:
    ``alpha`` is plane-major (D, H, W), plane 0 nearest the reference camera. Rays of the
    reference view run along the plane axis at fixed pixel. Rays of any other camera sample
    plane ``d`` at ``H_mpi_from_cam[d] @ (u, v, 1)`` (MPI pixels from camera pixels, bilinear,
    zero outside the planes). ``T_0 = 1``, ``T_{d+1} = T_d (1 − α_d)``.
"""

from __future__ import annotations

import torch

from . import _validate as check
from ._backend import dispatch


def _rays(alpha, H_mpi_from_cam, out_hw):
    alpha = check.tensor("alpha", alpha, ndim=3, layout="(D, H, W)")
    if H_mpi_from_cam is None:
        if out_hw is not None and tuple(out_hw) != tuple(alpha.shape[1:]):
            raise ValueError(
                f"out_hw must be alpha's (H, W) {tuple(alpha.shape[1:])} without a homography, got {out_hw}"
            )
        return alpha, None, tuple(alpha.shape[1:])
    H = check.homographies("H_mpi_from_cam", H_mpi_from_cam, planes=alpha.shape[0])
    check.same_device(alpha=alpha, H_mpi_from_cam=H)
    check.same_dtype(alpha=alpha, H_mpi_from_cam=H)
    if out_hw is None:
        raise ValueError("out_hw (H, W) of the camera is required with H_mpi_from_cam")
    return alpha, H, check.size("out_hw", out_hw)


def _no_rays(alpha: torch.Tensor, out_hw: tuple[int, int]) -> bool:
    """Nothing to march: no voxels, or a camera without pixels."""
    return alpha.numel() == 0 or out_hw[0] * out_hw[1] == 0


def transmittance(
    alpha: torch.Tensor,
    H_mpi_from_cam: torch.Tensor | None = None,
    out_hw: tuple[int, int] | None = None,
    *,
    backend: str | None = None,
) -> torch.Tensor:
    """Transmittance arriving at every plane along every ray.

    ``T_d = Π_{k<d} (1 − α_k)``

    Args:
        alpha: (D, H_mpi, W_mpi) opacity in [0, 1].
        H_mpi_from_cam: optional (D, 3, 3), camera pixels -> MPI pixels per plane; None for the
            reference view's own rays.
        out_hw: (H, W) of the camera (required with ``H_mpi_from_cam``).

    Returns:
        (D, H, W) transmittance ``T_0 .. T_{D-1}``.

    Example:
        >>> T = transmittance(torch.full((3, 1, 1), 0.5), backend="torch")
        >>> T.flatten().tolist()
        [1.0, 0.5, 0.25]
    """
    alpha, H, out_hw = _rays(alpha, H_mpi_from_cam, out_hw)
    return dispatch("march", "transmittance", backend, empty=_no_rays(alpha, out_hw))(alpha, H, out_hw)


def first_surface(
    alpha: torch.Tensor,
    gamma: float = 0.01,
    H_mpi_from_cam: torch.Tensor | None = None,
    out_hw: tuple[int, int] | None = None,
    *,
    backend: str | None = None,
) -> torch.Tensor:
    """Index of the first plane after which the transmittance is below ``gamma``.

    ``first = min { d : T_{d+1} < γ }``, or −1 where the ray never gets that opaque.

    Args:
        alpha: (D, H_mpi, W_mpi) opacity in [0, 1].
        gamma: transmittance threshold in (0, 1]; NVOS uses 0.01.
        H_mpi_from_cam, out_hw: as in :func:`transmittance`.

    Returns:
        (H, W) int64 plane index, −1 where none.
    """
    if not 0 < float(gamma) <= 1:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    alpha, H, out_hw = _rays(alpha, H_mpi_from_cam, out_hw)
    return dispatch("march", "first_surface", backend, empty=_no_rays(alpha, out_hw))(alpha, float(gamma), H, out_hw)
