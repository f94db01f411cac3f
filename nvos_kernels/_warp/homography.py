"""Warp homography family: plane-sweep warping and the fused mean/variance over views.

Same signatures and results as :mod:`nvos_kernels._torch.homography` (sampling in
:mod:`.common`). ``warp_mean_var`` never materialises the (M, C, D, H, W) stack: one thread per
output voxel and block of ``CB`` channels loops over the views, keeping the running sum and sum
of squares of its channels in registers, and writes mean and variance once.
"""

from __future__ import annotations

from typing import Any

import torch
import warp as wp

from . import common
from .common import bilerp3, bilerp4, taps

#: Channels per thread in ``warp_mean_var`` (accumulators held in registers).
CB = wp.constant(8)

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _warp_planes(
    src: wp.array3d(dtype=Any),
    H: wp.array3d(dtype=Any),
    channels: int,
    warped: wp.array4d(dtype=Any),
    valid: wp.array3d(dtype=wp.uint8),
):
    d, v, u = wp.tid()
    ix, w, ok = taps(H, d, u, v, src.shape[1], src.shape[2])
    valid[d, v, u] = wp.where(ok, wp.uint8(1), wp.uint8(0))
    for c in range(channels):
        warped[c, d, v, u] = bilerp3(src, c, ix, w)


@wp.kernel
def _warp_mean_var(
    src: wp.array4d(dtype=Any),
    H: wp.array3d(dtype=Any),  # (M * D, 3, 3): view m, plane d at m * D + d
    mean: wp.array4d(dtype=Any),
    var: wp.array4d(dtype=Any),
):
    b, d, v, u = wp.tid()
    views = src.shape[0]
    channels = src.shape[1]
    planes = mean.shape[1]
    s1 = wp.vector(length=CB, dtype=src.dtype)
    s2 = wp.vector(length=CB, dtype=src.dtype)
    for m in range(views):
        ix, w, ok = taps(H, m * planes + d, u, v, src.shape[2], src.shape[3])
        for k in range(CB):
            c = b * CB + k
            if c < channels:
                s = bilerp4(src, m, c, ix, w)
                s1[k] += s
                s2[k] += s * s
    n = src.dtype(views)
    for k in range(CB):
        c = b * CB + k
        if c < channels:
            mu = s1[k] / n
            mean[c, d, v, u] = mu
            var[c, d, v, u] = wp.max(s2[k] / n - mu * mu, src.dtype(0.0))


common.overloads(_warp_planes, src=3, H=3, warped=4)
common.overloads(_warp_mean_var, src=4, H=3, mean=4, var=4)


def warp_planes(src: torch.Tensor, H_src_from_ref: torch.Tensor, out_hw: tuple[int, int]):
    common.init(src.device)
    c, hs, ws = src.shape
    d = H_src_from_ref.shape[0]
    h, w = out_hw
    warped = torch.empty((c, d, h, w), dtype=src.dtype, device=src.device)  # the kernel writes every output
    valid = torch.empty((d, h, w), dtype=torch.uint8, device=src.device)
    common.launch(_warp_planes, (d, h, w), [src, H_src_from_ref, c, warped, valid], src.device)
    return warped, valid.view(torch.bool)


def warp_mean_var(src: torch.Tensor, H_src_from_ref: torch.Tensor, out_hw: tuple[int, int]):
    common.init(src.device)
    m, c, hs, ws = src.shape
    d = H_src_from_ref.shape[1]
    h, w = out_hw
    mean = torch.empty((c, d, h, w), dtype=src.dtype, device=src.device)  # the kernel writes every output
    var = torch.empty((c, d, h, w), dtype=src.dtype, device=src.device)
    blocks = (c + CB - 1) // CB
    H = H_src_from_ref.reshape(m * d, 3, 3)
    common.launch(_warp_mean_var, (blocks, d, h, w), [src, H, mean, var], src.device)
    return mean, var
