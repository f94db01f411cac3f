"""Taichi march family: transmittance along rays and the first voxel below γ.

Same signatures and results as :mod:`nvos_kernels._torch.march`. One thread per ray (output
pixel) loops over the planes front to back; with ``H_mpi_from_cam`` each plane's alpha is a
bilinear sample (:mod:`.common`), loaded ``UNROLL`` planes at a time. ``first_surface``
stops at the first hit.
"""

import taichi as ti
import torch

from . import common
from .common import bilerp3, load_h, taps

#: Planes loaded per step: independent loads in flight hide memory latency (one dependent
#: load per step reached ~54 % of the H100's copy bandwidth).
UNROLL = 4

#: Threads per GPU block. ``benchmarks/march_tuning.py`` sweeps both constants: on the H200,
#: 4 planes × 64 threads gave transmittance 75 % of the copy bandwidth (Taichi's default block,
#: 64 %) and first_surface 64 % (53 %).
BLOCK_DIM = 64


@ti.func
def plane_alpha(alpha: ti.template(), H: ti.template(), use_h: ti.template(), d, v, u):
    """Alpha of plane ``d`` seen by ray (v, u): the voxel itself, or a bilinear sample."""
    a = alpha[0, 0, 0]
    if ti.static(use_h):
        ix, iy, w, ok = taps(load_h(H, d), u, v, alpha.shape[1], alpha.shape[2])
        a = bilerp3(alpha, d, ix, iy, w)
    else:
        a = alpha[d, v, u]
    return a


@ti.func
def load_planes(alpha: ti.template(), H: ti.template(), use_h: ti.template(), d0, v, u, dt: ti.template()):
    """Alphas of planes d0 .. d0 + UNROLL - 1, loads issued together (the caller keeps them in range)."""
    a = ti.Vector.zero(dt, UNROLL)
    for k in ti.static(range(UNROLL)):
        a[k] = plane_alpha(alpha, H, use_h, d0 + k, v, u)
    return a


@common.cached_per_dtype
def _kernels(dt):
    # Each ray walks its planes in whole steps of UNROLL (no bounds test between the loads),
    # then the last planes % UNROLL one by one.
    @ti.kernel
    def transmittance(
        alpha: ti.types.ndarray(dtype=dt, ndim=3),
        H: ti.types.ndarray(dtype=dt, ndim=3),
        use_h: ti.template(),
        out: ti.types.ndarray(dtype=dt, ndim=3),
    ):
        planes = out.shape[0]
        whole = planes // UNROLL * UNROLL
        ti.loop_config(block_dim=BLOCK_DIM)
        for v, u in ti.ndrange(out.shape[1], out.shape[2]):
            t = ti.cast(1, dt)
            for i in range(planes // UNROLL):
                a = load_planes(alpha, H, use_h, i * UNROLL, v, u, dt)
                for k in ti.static(range(UNROLL)):
                    out[i * UNROLL + k, v, u] = t
                    t *= 1 - a[k]
            for d in range(whole, planes):
                out[d, v, u] = t
                t *= 1 - plane_alpha(alpha, H, use_h, d, v, u)

    @ti.kernel
    def first_surface(
        alpha: ti.types.ndarray(dtype=dt, ndim=3),
        gamma: dt,
        H: ti.types.ndarray(dtype=dt, ndim=3),
        use_h: ti.template(),
        out: ti.types.ndarray(dtype=ti.i64, ndim=2),
    ):
        planes = alpha.shape[0]
        whole = planes // UNROLL * UNROLL
        ti.loop_config(block_dim=BLOCK_DIM)
        for v, u in ti.ndrange(out.shape[0], out.shape[1]):
            t = ti.cast(1, dt)
            first = -1
            for i in range(planes // UNROLL):
                a = load_planes(alpha, H, use_h, i * UNROLL, v, u, dt)
                for k in ti.static(range(UNROLL)):
                    t *= 1 - a[k]  # non-increasing: once below gamma it stays below
                    if t < gamma and first < 0:
                        first = i * UNROLL + k
                if first >= 0:
                    break
            if first < 0:
                for d in range(whole, planes):
                    t *= 1 - plane_alpha(alpha, H, use_h, d, v, u)
                    if t < gamma:
                        first = d
                        break
            out[v, u] = first

    return transmittance, first_surface


def transmittance(alpha: torch.Tensor, H_mpi_from_cam: torch.Tensor | None, out_hw):
    common.init(alpha.device)
    out = alpha.new_empty((alpha.shape[0], *out_hw))
    use_h = H_mpi_from_cam is not None
    if common.launchable(alpha, out):  # the kernel writes every voxel: no fill pass
        H = H_mpi_from_cam if use_h else common.dummy_h(alpha)
        _kernels(common.ti_dtype(alpha))[0](alpha, H, use_h, out)
    else:
        out.fill_(1)  # an empty MPI seen from a camera lets all light through
    return out


def first_surface(alpha: torch.Tensor, gamma: float, H_mpi_from_cam: torch.Tensor | None, out_hw):
    common.init(alpha.device)
    out = torch.full(tuple(out_hw), -1, dtype=torch.long, device=alpha.device)
    use_h = H_mpi_from_cam is not None
    if common.launchable(alpha, out):
        H = H_mpi_from_cam if use_h else common.dummy_h(alpha)
        _kernels(common.ti_dtype(alpha))[1](alpha, gamma, H, use_h, out)
    return out
