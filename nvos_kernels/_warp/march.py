"""Warp march family: transmittance along rays and the first voxel below γ.

Same signatures and results as :mod:`nvos_kernels._torch.march`. One thread per ray (output
pixel) loops over the planes front to back; with ``H_mpi_from_cam`` each plane's alpha is a
bilinear sample (:func:`.common.sample3`). ``first_surface`` stops at the first hit.
"""

from __future__ import annotations

from typing import Any

import torch
import warp as wp

from . import common
from .common import sample3

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _transmittance(
    alpha: wp.array3d(dtype=Any),
    H: wp.array3d(dtype=Any),
    use_h: int,
    out: wp.array3d(dtype=Any),
):
    v, u = wp.tid()
    t = alpha.dtype(1.0)
    for d in range(out.shape[0]):
        out[d, v, u] = t
        t *= alpha.dtype(1.0) - sample3(alpha, H, use_h, d, v, u)


@wp.kernel
def _first_surface(
    alpha: wp.array3d(dtype=Any),
    gamma: Any,
    H: wp.array3d(dtype=Any),
    use_h: int,
    out: wp.array2d(dtype=wp.int64),
):
    v, u = wp.tid()
    t = alpha.dtype(1.0)
    first = wp.int64(-1)
    for d in range(alpha.shape[0]):
        t *= alpha.dtype(1.0) - sample3(alpha, H, use_h, d, v, u)
        if t < gamma:
            first = wp.int64(d)
            break
    out[v, u] = first


common.overloads(_transmittance, alpha=3, H=3, out=3)
for _dt in (wp.float32, wp.float64):
    wp.overload(_first_surface, {"alpha": wp.array3d(dtype=_dt), "gamma": _dt, "H": wp.array3d(dtype=_dt)})


def transmittance(alpha: torch.Tensor, H_mpi_from_cam: torch.Tensor | None, out_hw):
    common.init(alpha.device)
    out = alpha.new_empty((alpha.shape[0], *out_hw))  # the kernel writes every voxel: no fill pass
    H, use_h = common.homography_or_identity(alpha, H_mpi_from_cam)
    common.launch(_transmittance, tuple(out_hw), [alpha, H, int(use_h), out], alpha.device)
    return out


def first_surface(alpha: torch.Tensor, gamma: float, H_mpi_from_cam: torch.Tensor | None, out_hw):
    common.init(alpha.device)
    out = torch.empty(tuple(out_hw), dtype=torch.long, device=alpha.device)  # the kernel writes every ray
    H, use_h = common.homography_or_identity(alpha, H_mpi_from_cam)
    g = common.WP_FLOAT[alpha.dtype](gamma)
    common.launch(_first_surface, tuple(out_hw), [alpha, g, H, int(use_h), out], alpha.device)
    return out
