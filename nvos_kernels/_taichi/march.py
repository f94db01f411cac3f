"""Taichi march family: transmittance along rays and the first voxel below γ.

Same signatures and results as :mod:`nvos_kernels._torch.march`. One thread per ray (output
pixel) loops over the planes front to back, loading several planes at a time; with
``H_mpi_from_cam`` each plane's alpha is a bilinear sample (:mod:`.common`). ``first_surface``
stops at the first hit. On the CPU, transmittance along reference rays gives each thread
``common.lanes`` adjacent rays, so that LLVM vectorises across them.
"""

import taichi as ti
import torch

from . import common
from .common import bilerp3, load_h, taps

#: Planes loaded per step (independent loads in flight hide memory latency) and threads per GPU
#: block, per kernel. Swept by ``benchmarks/kernel_tuning.py`` at the paper's size
#: (``benchmarks/RESULTS.md ## kernels``): on an H200, transmittance 4 × 256 reaches 76 % of the
#: copy bandwidth and first_surface 8 × 256 71 % (2 planes per step: 59 %); on an H100 the same
#: constants reach 90 % and 94 % in back-to-back calls. The loop is 2-D over rays with the planes
#: inside: a plain Taichi 3-D copy kernel (one ndrange over all voxels) reached only 43 % of
#: ``torch.clone`` on the same shape on the H200, limited by its index arithmetic.
UNROLL_TRANSMITTANCE = 4
UNROLL_FIRST_SURFACE = 8
BLOCK_DIM = 256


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
def load_planes(alpha: ti.template(), H: ti.template(), use_h: ti.template(), d0, v, u, n: ti.template(),
                dt: ti.template()):
    """Alphas of planes d0 .. d0 + n - 1, loads issued together (the caller keeps them in range)."""
    a = ti.Vector.zero(dt, n)
    for k in ti.static(range(n)):
        a[k] = plane_alpha(alpha, H, use_h, d0 + k, v, u)
    return a


@ti.func
def transmittance_rays(alpha: ti.template(), H: ti.template(), use_h: ti.template(), out: ti.template(), v, u0,
                       lanes: ti.template(), dt: ti.template()):
    """T along the rays (v, u0) .. (v, u0 + lanes - 1), ``UNROLL_TRANSMITTANCE`` planes per step."""
    n = ti.static(UNROLL_TRANSMITTANCE)
    planes = out.shape[0]
    t = ti.Vector.one(dt, lanes)
    for i in range(planes // n):
        a = ti.Matrix.zero(dt, n, lanes)
        for j in ti.static(range(lanes)):
            p = load_planes(alpha, H, use_h, i * n, v, u0 + j, n, dt)
            for k in ti.static(range(n)):
                a[k, j] = p[k]
        for k in ti.static(range(n)):
            for j in ti.static(range(lanes)):
                out[i * n + k, v, u0 + j] = t[j]
                t[j] *= 1 - a[k, j]
    for d in range(planes // n * n, planes):
        for j in ti.static(range(lanes)):
            out[d, v, u0 + j] = t[j]
            t[j] *= 1 - plane_alpha(alpha, H, use_h, d, v, u0 + j)


@common.cached_per_dtype
def _kernels(dt):
    # Each ray walks its planes in whole steps of n = UNROLL_* planes (no bounds test between
    # the loads), then the last planes % n one by one. Transmittance on the CPU marches
    # ``common.lanes`` adjacent rays per thread, the columns left over (``ragged``) one by one.
    @ti.kernel
    def transmittance(
        alpha: ti.types.ndarray(dtype=dt, ndim=3),
        H: ti.types.ndarray(dtype=dt, ndim=3),
        use_h: ti.template(),
        out: ti.types.ndarray(dtype=dt, ndim=3),
        ragged: ti.template(),
    ):
        lanes = ti.static(common.lanes(use_h))
        rows, cols = out.shape[1], out.shape[2]
        ti.loop_config(block_dim=BLOCK_DIM)
        for v, b in ti.ndrange(rows, cols // lanes):
            transmittance_rays(alpha, H, use_h, out, v, b * lanes, lanes, dt)
        if ti.static(ragged):
            for v, r in ti.ndrange(rows, cols % lanes):
                transmittance_rays(alpha, H, use_h, out, v, cols // lanes * lanes + r, 1, dt)

    @ti.kernel
    def first_surface(
        alpha: ti.types.ndarray(dtype=dt, ndim=3),
        gamma: dt,
        H: ti.types.ndarray(dtype=dt, ndim=3),
        use_h: ti.template(),
        out: ti.types.ndarray(dtype=ti.i64, ndim=2),
    ):
        n = ti.static(UNROLL_FIRST_SURFACE)
        planes = alpha.shape[0]
        whole = planes // n * n
        ti.loop_config(block_dim=BLOCK_DIM)
        for v, u in ti.ndrange(out.shape[0], out.shape[1]):
            t = ti.cast(1, dt)
            first = -1
            for i in range(planes // n):
                a = load_planes(alpha, H, use_h, i * n, v, u, n, dt)
                for k in ti.static(range(n)):
                    t *= 1 - a[k]  # non-increasing: once below gamma it stays below
                    if t < gamma and first < 0:
                        first = i * n + k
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
    out = alpha.new_empty((alpha.shape[0], *out_hw))  # the kernel writes every voxel: no fill pass
    H, use_h = common.homography_or_identity(alpha, H_mpi_from_cam)
    _kernels(common.ti_dtype(alpha))[0](alpha, H, use_h, out, common.ragged(out.shape[2], use_h))
    return out


def first_surface(alpha: torch.Tensor, gamma: float, H_mpi_from_cam: torch.Tensor | None, out_hw):
    common.init(alpha.device)
    out = torch.empty(tuple(out_hw), dtype=torch.long, device=alpha.device)  # the kernel writes every ray
    H, use_h = common.homography_or_identity(alpha, H_mpi_from_cam)
    _kernels(common.ti_dtype(alpha))[1](alpha, gamma, H, use_h, out)
    return out
