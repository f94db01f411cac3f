"""Volume rendering of per-voxel values of an MPI into any camera.

Convention:
    as in :mod:`nvos_kernels.march`: ``alpha`` (D, H, W) and ``values`` (C, D, H, W)
    plane-major, plane 0 nearest; other cameras sample plane ``d`` at
    ``H_mpi_from_cam[d] @ (u, v, 1)`` (bilinear, zero outside). Front to back:
    ``T_0 = 1``, ``T_{d+1} = T_d (1 − α_d)``, ``out = Σ_d T_d α_d v_d``.
"""

from __future__ import annotations

import torch

from . import _validate as check
from ._backend import dispatch, in_channel_groups
from .march import _no_rays, _rays


def composite(
    alpha: torch.Tensor,
    values: torch.Tensor,
    H_mpi_from_cam: torch.Tensor | None = None,
    out_hw: tuple[int, int] | None = None,
    *,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Composite per-voxel values front to back into a camera.

    ``image[c] = Σ_d T_d α_d values[c, d]``, ``opacity = Σ_d T_d α_d = 1 − T_D``.
    Differentiable with respect to ``alpha`` and ``values``.

    Args:
        alpha: (D, H_mpi, W_mpi) opacity in [0, 1].
        values: (C, D, H_mpi, W_mpi) per-voxel values (colour, mask, features).
        H_mpi_from_cam: optional (D, 3, 3), camera pixels -> MPI pixels; None renders the
            reference view's own rays.
        out_hw: (H, W) of the camera (required with ``H_mpi_from_cam``).

    Returns:
        image: (C, H, W); opacity: (H, W).

    Example:
        >>> a = torch.tensor([0.5, 1.0]).view(2, 1, 1); v = torch.tensor([2.0, 4.0]).view(1, 2, 1, 1)
        >>> image, opacity = composite(a, v, backend="torch")
        >>> image.item(), opacity.item()
        (3.0, 1.0)
    """
    alpha, H, out_hw = _rays(alpha, H_mpi_from_cam, out_hw)
    values = check.tensor("values", values, ndim=4, layout="(C, D, H, W)")
    if tuple(values.shape[1:]) != tuple(alpha.shape):
        want = ", ".join(map(str, alpha.shape))
        raise ValueError(f"values must be (C, {want}) to match alpha, got {tuple(values.shape)}")
    check.same_device(alpha=alpha, values=values)
    check.same_dtype(alpha=alpha, values=values)
    fn = dispatch("composite", "composite", backend, empty=_no_rays(alpha, out_hw))
    return in_channel_groups(fn, alpha, values, H, out_hw)
