"""Taichi composite family: front-to-back over-compositing with early termination.

Same signature and results as :mod:`nvos_kernels._torch.composite`, within
``T_STOP · max|values|``: a ray stops once its transmittance falls below
:data:`.common.T_STOP` (1e-6), so the planes behind contribute nothing.

Forward: one thread per output pixel and block of ``CB`` channels marches the planes, the
channel sums held in registers, ``UNROLL`` planes per step (on the CPU, ``common.lanes``
adjacent reference rays per thread instead, until all of them stop). Backward (a Taichi kernel
behind the module-level :class:`CompositeFunction`): one thread per pixel recomputes the
transmittance front to back (keeping ``T_d`` in a (D, H, W) scratch), then walks back to front
with the suffix

    S_d = Σ_{k>d} Π_{d<j<k} (1 − α_j) α_k (g·v_k),   S_{d−1} = α_d (g·v_d) + (1 − α_d) S_d,

    dL/dα_d = T_d (g·v_d − S_d),   dL/dv_d = T_d α_d g

(``g·v`` includes the opacity gradient as a channel of ones). There is no division by
``1 − α_d``, so fully opaque planes are exact. The backward also covers the planes just
behind the stopping point (until their own transmittance, counted from there, falls below
``T_STOP``): an opaque plane's alpha gradient depends on what it hides. With homographies the
sample gradients are scattered to the four bilinear taps with atomic adds. On the CPU both
passes march ``common.lanes`` adjacent reference rays per thread (each ray joins the backward
walk at its own last plane; the bookkeeping of where that is stays branch-free, so the lanes
vectorise: on the 2-core VM CPU at the small benchmark size that took the backward kernel from
7.6 to 4.5 ms, best of its calls). Reference rays write every voxel's gradient (zeros behind
the last plane); camera rays scatter-add into zeroed buffers.
"""

import taichi as ti
import torch

from .. import _autograd
from . import common
from .common import T_STOP, bilerp3, bilerp4, load_h, scatter3, scatter4, taps

#: Channels per thread in the forward pass (accumulators held in registers).
CB = 4

#: Planes per step of the forward pass where a thread marches one reference ray (loads in flight
#: hide memory latency), and threads per GPU block (None: Taichi's default); swept by
#: ``benchmarks/kernel_tuning.py`` (``benchmarks/RESULTS.md ## kernels``). On an H100 every unroll
#: in 1..8 and block size in 64..512 reaches 86–92 % of the copy bandwidth, within the run-to-run
#: spread: the kernel reads at ~90 % of what the GPU reads (``torch.sum`` of the same inputs reaches
#: 103–104 % of a clone's GB/s). 4 is kept for GPUs with more bandwidth, which may need more
#: bytes in flight (an H200 reached 75 % at one plane per step; 4 planes not measured there).
#: Camera rays march one plane per step: unrolled (16 bilinear loads per plane) they ran 1.5×
#: slower on the H100 (4.38 vs 2.98 ms).
UNROLL = 4
BLOCK_DIM = None


@ti.func
def alpha_at(alpha: ti.template(), use_h: ti.template(), d, v, u, ix, iy, w):
    """Alpha of plane ``d`` on ray (v, u): the voxel, or the sample at taps (ix, iy, w)."""
    a = alpha[0, 0, 0]
    if ti.static(use_h):
        a = bilerp3(alpha, d, ix, iy, w)
    else:
        a = alpha[d, v, u]
    return a


@ti.func
def value_at(values: ti.template(), use_h: ti.template(), c, d, v, u, ix, iy, w):
    """Channel ``c`` of plane ``d`` on ray (v, u), as :func:`alpha_at`."""
    x = values[0, 0, 0, 0]
    if ti.static(use_h):
        x = bilerp4(values, c, d, ix, iy, w)
    else:
        x = values[c, d, v, u]
    return x


@common.cached_per_dtype
def _kernels(dt):
    @ti.func
    def plane_taps(H: ti.template(), use_h: ti.template(), d, v, u, hs, ws):
        ix = ti.Vector([u, u])
        iy = ti.Vector([v, v])
        w = ti.Vector.zero(dt, 4)
        if ti.static(use_h):
            ix, iy, w, _ = taps(load_h(H, d), u, v, hs, ws)
        return ix, iy, w

    @ti.func
    def forward_planes(alpha: ti.template(), values: ti.template(), H: ti.template(), use_h: ti.template(),
                       channels, b, v, u0, lanes: ti.template(), d0, n: ti.template(), acc, op, t):
        """Planes d0 .. d0 + n - 1 of the rays added to (acc, op, t): every load issued before the products."""
        hs, ws = alpha.shape[1], alpha.shape[2]
        a = ti.Matrix.zero(dt, n, lanes)
        x = ti.Matrix.zero(dt, n * CB, lanes)
        for k in ti.static(range(n)):
            for j in ti.static(range(lanes)):
                ix, iy, w = plane_taps(H, use_h, d0 + k, v, u0 + j, hs, ws)
                a[k, j] = alpha_at(alpha, use_h, d0 + k, v, u0 + j, ix, iy, w)
                for q in ti.static(range(CB)):
                    if b * CB + q < channels:
                        x[k * CB + q, j] = value_at(values, use_h, b * CB + q, d0 + k, v, u0 + j, ix, iy, w)
        for k in ti.static(range(n)):
            for j in ti.static(range(lanes)):
                weight = t[j] * a[k, j]
                for q in ti.static(range(CB)):
                    acc[q, j] += weight * x[k * CB + q, j]
                op[j] += weight
                t[j] *= 1 - a[k, j]
        return acc, op, t

    @ti.func
    def forward_rays(alpha: ti.template(), values: ti.template(), H: ti.template(), use_h: ti.template(), channels,
                     image: ti.template(), opacity: ti.template(), b, v, u0, lanes: ti.template()):
        """Channel block ``b`` of the rays (v, u0) .. (v, u0 + lanes - 1), marched together: whole steps of
        ``UNROLL`` planes (a reference ray per thread; CPU lanes load side by side instead, and a camera
        ray's bilinear taps are loads enough), then the rest one by one."""
        n = ti.static(UNROLL if lanes == 1 and not use_h else 1)
        planes = alpha.shape[0]
        acc = ti.Matrix.zero(dt, CB, lanes)
        op = ti.Vector.zero(dt, lanes)
        t = ti.Vector.one(dt, lanes)
        stopped = False
        for i in range(planes // n):
            acc, op, t = forward_planes(alpha, values, H, use_h, channels, b, v, u0, lanes, i * n, n, acc, op, t)
            if t.max() < T_STOP:  # every lane is done
                stopped = True
                break
        if not stopped:
            for d in range(planes // n * n, planes):
                acc, op, t = forward_planes(alpha, values, H, use_h, channels, b, v, u0, lanes, d, 1, acc, op, t)
        for j in ti.static(range(lanes)):
            for k in ti.static(range(CB)):
                c = b * CB + k
                if c < channels:
                    image[c, v, u0 + j] = acc[k, j]
            if b == 0:
                opacity[v, u0 + j] = op[j]

    @ti.kernel
    def forward(
        alpha: ti.types.ndarray(dtype=dt, ndim=3),
        values: ti.types.ndarray(dtype=dt, ndim=4),
        H: ti.types.ndarray(dtype=dt, ndim=3),
        use_h: ti.template(),
        channels: ti.i32,
        image: ti.types.ndarray(dtype=dt, ndim=3),
        opacity: ti.types.ndarray(dtype=dt, ndim=2),
        ragged: ti.template(),
    ):
        lanes = ti.static(common.lanes(use_h))
        blocks = ti.max((channels + CB - 1) // CB, 1)
        rows, cols = opacity.shape[0], opacity.shape[1]
        ti.loop_config(block_dim=BLOCK_DIM)
        for b, v, g in ti.ndrange(blocks, rows, cols // lanes):
            forward_rays(alpha, values, H, use_h, channels, image, opacity, b, v, g * lanes, lanes)
        if ti.static(ragged):  # the columns left over, one by one
            for b, v, r in ti.ndrange(blocks, rows, cols % lanes):
                forward_rays(alpha, values, H, use_h, channels, image, opacity, b, v, cols // lanes * lanes + r, 1)

    @ti.func
    def backward_rays(alpha: ti.template(), values: ti.template(), H: ti.template(), use_h: ti.template(), channels,
                      g_image: ti.template(), g_opacity: ti.template(), t_scratch: ti.template(),
                      g_alpha: ti.template(), g_values: ti.template(), v, u0, lanes: ti.template()):
        """Gradients along the rays (v, u0) .. (v, u0 + lanes - 1), marched together."""
        planes, hs, ws = alpha.shape[0], alpha.shape[1], alpha.shape[2]
        # Front to back: T_d, and per ray the last plane whose gradient is not negligible.
        t = ti.Vector.one(dt, lanes)
        behind = ti.Vector.one(dt, lanes)  # transmittance counted from the forward's stopping plane
        stopped = ti.Vector.zero(ti.i32, lanes)
        found = ti.Vector.zero(ti.i32, lanes)
        last = ti.Vector.one(ti.i32, lanes) * (planes - 1)
        for d in range(planes):
            for j in ti.static(range(lanes)):  # branch-free, so that the CPU lanes vectorise
                ix, iy, w = plane_taps(H, use_h, d, v, u0 + j, hs, ws)
                a = alpha_at(alpha, use_h, d, v, u0 + j, ix, iy, w)
                t_scratch[d, v, u0 + j] = t[j]  # (past a ray's last plane: scratch, never read)
                t[j] *= 1 - a
                behind[j] = ti.select(stopped[j], behind[j] * (1 - a), behind[j])
                reached = stopped[j] & (1 - found[j]) & ti.cast(behind[j] < T_STOP, ti.i32)
                last[j] = ti.select(reached, d, last[j])
                found[j] |= reached
                stopped[j] |= ti.cast(t[j] < T_STOP, ti.i32)
            if found.min() == 1:
                break
        # Back to front with the suffix sum S_d (no division by 1 - alpha).
        top = last.max()
        s = ti.Vector.zero(dt, lanes)
        for i in range(top + 1):
            d = top - i
            if ti.static(use_h):  # one ray; its samples' gradients scatter to the bilinear taps
                u = u0
                ix, iy, w = plane_taps(H, use_h, d, v, u, hs, ws)
                a = alpha_at(alpha, use_h, d, v, u, ix, iy, w)
                tt = t_scratch[d, v, u]
                gv = g_opacity[v, u]
                for c in range(channels):
                    gv += g_image[c, v, u] * value_at(values, use_h, c, d, v, u, ix, iy, w)
                scatter3(g_alpha, d, ix, iy, w, tt * (gv - s[0]))
                for c in range(channels):
                    scatter4(g_values, c, d, ix, iy, w, tt * a * g_image[c, v, u])
                s[0] = a * gv + (1 - a) * s[0]
            else:  # reference rays, lanes side by side; a ray joins at its own last plane
                gv = ti.Vector.zero(dt, lanes)
                for j in ti.static(range(lanes)):
                    gv[j] = g_opacity[v, u0 + j]
                for c in range(channels):
                    for j in ti.static(range(lanes)):
                        gv[j] += g_image[c, v, u0 + j] * values[c, d, v, u0 + j]
                weight = ti.Vector.zero(dt, lanes)
                for j in ti.static(range(lanes)):
                    active = d <= last[j]
                    a = alpha[d, v, u0 + j]
                    tt = t_scratch[d, v, u0 + j]
                    g_alpha[d, v, u0 + j] = ti.select(active, tt * (gv[j] - s[j]), 0)
                    weight[j] = ti.select(active, tt * a, 0)
                    s[j] = ti.select(active, a * gv[j] + (1 - a) * s[j], s[j])
                for c in range(channels):
                    for j in ti.static(range(lanes)):
                        g_values[c, d, v, u0 + j] = weight[j] * g_image[c, v, u0 + j]
        if ti.static(not use_h):  # the planes behind every ray's last one: their gradients are zero
            for d in range(top + 1, planes):
                for j in ti.static(range(lanes)):
                    g_alpha[d, v, u0 + j] = 0
                for c in range(channels):
                    for j in ti.static(range(lanes)):
                        g_values[c, d, v, u0 + j] = 0

    @ti.kernel
    def backward(
        alpha: ti.types.ndarray(dtype=dt, ndim=3),
        values: ti.types.ndarray(dtype=dt, ndim=4),
        H: ti.types.ndarray(dtype=dt, ndim=3),
        use_h: ti.template(),
        channels: ti.i32,
        g_image: ti.types.ndarray(dtype=dt, ndim=3),
        g_opacity: ti.types.ndarray(dtype=dt, ndim=2),
        t_scratch: ti.types.ndarray(dtype=dt, ndim=3),
        g_alpha: ti.types.ndarray(dtype=dt, ndim=3),
        g_values: ti.types.ndarray(dtype=dt, ndim=4),
        ragged: ti.template(),
    ):
        lanes = ti.static(common.lanes(use_h))
        rows, cols = g_opacity.shape[0], g_opacity.shape[1]
        for v, g in ti.ndrange(rows, cols // lanes):
            backward_rays(alpha, values, H, use_h, channels, g_image, g_opacity, t_scratch, g_alpha, g_values,
                          v, g * lanes, lanes)
        if ti.static(ragged):  # the columns left over, one by one
            for v, r in ti.ndrange(rows, cols % lanes):
                backward_rays(alpha, values, H, use_h, channels, g_image, g_opacity, t_scratch, g_alpha, g_values,
                              v, cols // lanes * lanes + r, 1)

    return forward, backward


def _forward(alpha, values, H, out_hw):
    c = values.shape[0]
    H_k, use_h = common.homography_or_identity(alpha, H)
    image = alpha.new_empty((c, *out_hw))  # the kernel writes every pixel: no fill pass
    opacity = alpha.new_empty(tuple(out_hw))
    # No channels (opacity alone): the kernel never reads or writes them, but Taichi needs arrays that hold data.
    values_k = values if c > 0 else alpha.new_zeros((1, 1, 1, 1))
    image_k = image if c > 0 else alpha.new_zeros((1, 1, 1))
    ragged = common.ragged(out_hw[1], use_h)
    _kernels(common.ti_dtype(alpha))[0](alpha, values_k, H_k, use_h, c, image_k, opacity, ragged)
    return image, opacity


def _backward(alpha, values, H, out_hw, g_image, g_opacity):
    c = values.shape[0]
    H_k, use_h = common.homography_or_identity(alpha, H)
    # Reference rays write every voxel's gradient; camera rays scatter-add theirs into zeros.
    alloc = torch.zeros_like if use_h else torch.empty_like
    g_alpha = alloc(alpha)
    g_values = alloc(values)
    values_k = values if c > 0 else alpha.new_zeros((1, 1, 1, 1))  # no channels: never touched (see _forward)
    g_values_k = g_values if c > 0 else alpha.new_zeros((1, 1, 1, 1))
    g_image_k = g_image if c > 0 else alpha.new_zeros((1, 1, 1))
    t_scratch = alpha.new_empty((alpha.shape[0], *out_hw))
    ragged = common.ragged(out_hw[1], use_h)
    _kernels(common.ti_dtype(alpha))[1](
        alpha, values_k, H_k, use_h, c, g_image_k, g_opacity, t_scratch, g_alpha, g_values_k, ragged
    )
    return g_alpha, g_values


CompositeFunction, composite = _autograd.differentiable_composite("Taichi", common.init, _forward, _backward)
