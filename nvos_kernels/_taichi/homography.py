"""Taichi homography family: plane-sweep warping and the fused mean/variance over views.

Same signatures and results as :mod:`nvos_kernels._torch.homography` (sampling in
:mod:`.common`). ``warp_mean_var`` never materialises the (M, C, D, H, W) stack: one thread
per output voxel and block of ``CB`` channels loops over the views, keeping the running sum
and sum of squares of its channels in registers, and writes mean and variance once.
"""

import taichi as ti
import torch

from . import common
from .common import bilerp3, bilerp4, load_h, load_h4, taps

#: Channels per thread in ``warp_mean_var`` (accumulators held in registers).
CB = 8


@common.cached_per_dtype
def _kernels(dt):
    @ti.kernel
    def warp_planes(
        src: ti.types.ndarray(dtype=dt, ndim=3),
        H: ti.types.ndarray(dtype=dt, ndim=3),
        channels: ti.i32,
        warped: ti.types.ndarray(dtype=dt, ndim=4),
        valid: ti.types.ndarray(dtype=ti.u8, ndim=3),
    ):
        hs, ws = src.shape[1], src.shape[2]
        for d, v, u in ti.ndrange(valid.shape[0], valid.shape[1], valid.shape[2]):
            ix, iy, w, ok = taps(load_h(H, d), u, v, hs, ws)
            valid[d, v, u] = ti.u8(ok)
            for c in range(channels):
                warped[c, d, v, u] = bilerp3(src, c, ix, iy, w)

    @ti.kernel
    def warp_mean_var(
        src: ti.types.ndarray(dtype=dt, ndim=4),
        H: ti.types.ndarray(dtype=dt, ndim=4),
        mean: ti.types.ndarray(dtype=dt, ndim=4),
        var: ti.types.ndarray(dtype=dt, ndim=4),
    ):
        views, channels, hs, ws = src.shape[0], src.shape[1], src.shape[2], src.shape[3]
        blocks = (channels + CB - 1) // CB
        for b, d, v, u in ti.ndrange(blocks, mean.shape[1], mean.shape[2], mean.shape[3]):
            s1 = ti.Vector.zero(dt, CB)
            s2 = ti.Vector.zero(dt, CB)
            for m in range(views):
                ix, iy, w, ok = taps(load_h4(H, m, d), u, v, hs, ws)
                for k in ti.static(range(CB)):
                    c = b * CB + k
                    if c < channels:
                        s = bilerp4(src, m, c, ix, iy, w)
                        s1[k] += s
                        s2[k] += s * s
            for k in ti.static(range(CB)):
                c = b * CB + k
                if c < channels:
                    mu = s1[k] / views
                    mean[c, d, v, u] = mu
                    var[c, d, v, u] = ti.max(s2[k] / views - mu * mu, 0)

    return warp_planes, warp_mean_var


def warp_planes(src: torch.Tensor, H_src_from_ref: torch.Tensor, out_hw: tuple[int, int]):
    common.init(src.device)
    c, hs, ws = src.shape
    d = H_src_from_ref.shape[0]
    h, w = out_hw
    warped = torch.empty((c, d, h, w), dtype=src.dtype, device=src.device)  # the kernel writes every output
    valid = torch.empty((d, h, w), dtype=torch.uint8, device=src.device)
    # A source with no channels still has a validity mask: launch on a stand-in channel (its size
    # is the source's, which the taps read); the warped stand-in is never written.
    src_k = src if c > 0 else src.new_zeros((1, hs, ws))
    out_k = warped if c > 0 else src.new_zeros((1, 1, 1, 1))
    _kernels(common.ti_dtype(src))[0](src_k, H_src_from_ref, c, out_k, valid)
    return warped, valid.view(torch.bool)


def warp_mean_var(src: torch.Tensor, H_src_from_ref: torch.Tensor, out_hw: tuple[int, int]):
    common.init(src.device)
    c = src.shape[1]
    d = H_src_from_ref.shape[1]
    h, w = out_hw
    mean = torch.empty((c, d, h, w), dtype=src.dtype, device=src.device)  # the kernel writes every output
    var = torch.empty((c, d, h, w), dtype=src.dtype, device=src.device)
    _kernels(common.ti_dtype(src))[1](src, H_src_from_ref, mean, var)
    return mean, var
