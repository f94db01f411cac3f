"""Warp grid family: ray marching through a dense world-space voxel grid (CPU and CUDA).

Same signatures and results as :mod:`nvos_kernels._torch.grid` (conventions:
:mod:`nvos_kernels.grid`), within ``T_STOP · max|values|``, and the maths of
``nvos_kernels._taichi.grid``: one thread per ray (the composite's forward: per ray and block of
``CB`` channels) clips the ray to the box and walks its samples front to back, stopping once
``T < T_STOP`` (``grid_march``: and below ``gamma``); samples in empty blocks of the occupancy
grid read nothing. The composite's backward (behind :class:`GridCompositeFunction`) walks each
ray once: ``∂L/∂σ_k = step · (T_{k+1} gv_k − (total − Σ_{m<=k} w_m gv_m))`` with the total
``Σ_k w_k gv_k`` from the forward's outputs, and ``∂L/∂v_c(x_k) = w_k g_image[c]``, scattered to
the eight trilinear taps with atomic adds. Values of any strides are indexed as they lie (a
channels-last view too). ``grid_samples`` runs one kernel twice, as Taichi's: count each ray's entries, then
write them from its offset in the exclusive prefix sum of the counts (a ray stops once
``T ≤ min_weight``: exact). ``total_variation_grad``: one thread per element of the (A, B, C, D) array adds
its own clamped differences to its six neighbours (no atomics).
"""

from __future__ import annotations

from typing import Any

import torch
import warp as wp

from .. import _autograd
from .._torch.grid import COMPOSITE_ARGS, MAX_SAMPLES, cell_scale, counted_entries
from . import common

#: Channels per thread in the composite's forward pass (accumulators held in registers).
CB = wp.constant(4)
_T_STOP = wp.constant(common.T_STOP)
_MAX_SAMPLES = wp.constant(MAX_SAMPLES)

wp.set_module_options({"enable_backward": False})


@wp.func
def sample_range(origins: wp.array2d(dtype=Any), directions: wp.array2d(dtype=Any), near: wp.array(dtype=Any),
                 far: wp.array(dtype=Any), lo: Any, hi: Any, step: Any, n: int):
    """First sample and count covering the box (the twin's slab test and ``sample_range``)."""
    inf = near.dtype(wp.inf)
    t_in = -inf
    t_out = inf
    for a in range(3):
        o = origins[n, a]
        d = directions[n, a]
        if d == near.dtype(0.0):
            if o < lo[a] or o > hi[a]:
                t_in = inf
        else:
            ta = (lo[a] - o) / d
            tb = (hi[a] - o) / d
            t_in = wp.max(t_in, wp.min(ta, tb))
            t_out = wp.min(t_out, wp.max(ta, tb))
    start = wp.max(t_in, near[n])
    end = wp.min(far[n], t_out + step)
    k0 = int(0)  # noqa: UP018 - Warp needs dynamic variables to assign in a branch
    count = int(0)  # noqa: UP018
    if t_out >= start and far[n] > near[n]:
        half = near.dtype(0.5)
        first = wp.min((start - near[n]) / step - half, near.dtype(_MAX_SAMPLES))
        last = wp.min((end - near[n]) / step - half, near.dtype(_MAX_SAMPLES))
        k0 = wp.max(int(wp.floor(first)), 1) - 1
        count = wp.max(int(wp.ceil(last)) + 1 - k0, 0)
    return k0, count


@wp.func
def taps(grid: wp.array4d(dtype=Any), origins: wp.array2d(dtype=Any), directions: wp.array2d(dtype=Any), n: int,
         t: Any, lo: Any, hi: Any, scale: Any):
    """Taps of the ray's point at depth ``t``, as the twin's ``taps``: lower and upper voxel indices,
    the upper weights (the lower ones are ``1 −`` them), and ``inside``."""
    inside = bool(True)  # noqa: UP018 - Warp needs a dynamic variable to mutate in a loop
    i0 = wp.vec3i(0, 0, 0)
    i1 = wp.vec3i(0, 0, 0)
    frac = wp.vector(grid.dtype(0.0), grid.dtype(0.0), grid.dtype(0.0))
    for a in range(3):
        x = origins[n, a] + t * directions[n, a]
        inside = inside and x >= lo[a] and x <= hi[a]
        top = grid.shape[a + 1] - 1
        f = wp.min(wp.max((x - lo[a]) * scale[a] - grid.dtype(0.5), grid.dtype(0.0)), grid.dtype(top))
        fl = wp.floor(f)
        i0[a] = int(fl)
        i1[a] = wp.min(i0[a] + 1, top)
        frac[a] = f - fl
    return i0, i1, frac, inside


@wp.func
def tap(i0: wp.vec3i, i1: wp.vec3i, frac: Any, one: Any, dx: int, dy: int, dz: int):
    """Tap (dx, dy, dz) of the eight: its voxel and weight."""
    ix = wp.where(dx == 0, i0[0], i1[0])
    iy = wp.where(dy == 0, i0[1], i1[1])
    iz = wp.where(dz == 0, i0[2], i1[2])
    wx = wp.where(dx == 0, one - frac[0], frac[0])
    wy = wp.where(dy == 0, one - frac[1], frac[1])
    wz = wp.where(dz == 0, one - frac[2], frac[2])
    return wp.vec3i(ix, iy, iz), wx * wy * wz


@wp.func
def trilerp(grid: wp.array4d(dtype=Any), c: int, i0: wp.vec3i, i1: wp.vec3i, frac: Any):
    """``grid[c]`` of a (C, X, Y, Z) array at the taps, in the twin's tap order."""
    s = grid.dtype(0.0)
    for dx in range(2):
        for dy in range(2):
            for dz in range(2):
                v, w = tap(i0, i1, frac, grid.dtype(1.0), dx, dy, dz)
                s += w * grid[c, v[0], v[1], v[2]]
    return s


@wp.func
def splat(grid: wp.array4d(dtype=Any), c: int, i0: wp.vec3i, i1: wp.vec3i, frac: Any, g: Any):
    """Adjoint of :func:`trilerp`: atomically add each tap's weight times ``g`` to ``grid[c]``."""
    for dx in range(2):
        for dy in range(2):
            for dz in range(2):
                v, w = tap(i0, i1, frac, grid.dtype(1.0), dx, dy, dz)
                if w != grid.dtype(0.0):
                    wp.atomic_add(grid, c, v[0], v[1], v[2], w * g)


@wp.func
def occupied(occ: wp.array3d(dtype=wp.uint8), use_occ: int, block: int, i0: wp.vec3i):
    """Whether the block of the lower taps may hold density (always, without occupancy)."""
    ok = bool(True)  # noqa: UP018 - a dynamic variable
    if use_occ != 0:
        ok = occ[i0[0] // block, i0[1] // block, i0[2] // block] != wp.uint8(0)
    return ok


@wp.func
def sample(density: wp.array4d(dtype=Any), lo: Any, hi: Any, scale: Any, origins: wp.array2d(dtype=Any),
           directions: wp.array2d(dtype=Any), near: wp.array(dtype=Any), far: wp.array(dtype=Any), step: Any,
           occ: wp.array3d(dtype=wp.uint8), block: int, use_occ: int, n: int, k: int):
    """Sample ``k`` of ray ``n``: its depth, its taps, its alpha and whether it was read (before ``far``, inside
    the box, in an occupied block; else alpha is 0)."""
    t = near[n] + (density.dtype(k) + density.dtype(0.5)) * step
    i0, i1, frac, inside = taps(density, origins, directions, n, t, lo, hi, scale)
    seen = t < far[n] and inside and occupied(occ, use_occ, block, i0)
    alpha = density.dtype(0.0)
    if seen:
        alpha = density.dtype(1.0) - wp.exp(-trilerp(density, 0, i0, i1, frac) * step)
    return t, i0, i1, frac, alpha, seen


@wp.kernel
def _march(
    density: wp.array4d(dtype=Any),
    lo: Any,
    hi: Any,
    scale: Any,
    origins: wp.array2d(dtype=Any),
    directions: wp.array2d(dtype=Any),
    near: wp.array(dtype=Any),
    far: wp.array(dtype=Any),
    step: Any,
    gamma: Any,
    occ: wp.array3d(dtype=wp.uint8),
    block: int,
    use_occ: int,
    out: wp.array2d(dtype=Any),
):
    n = wp.tid()
    one = density.dtype(1.0)
    inf = density.dtype(wp.inf)
    stop = wp.min(density.dtype(_T_STOP), gamma)
    k0, count = sample_range(origins, directions, near, far, lo, hi, step, n)
    t_left = one
    opacity = density.dtype(0.0)
    best = density.dtype(0.0)
    best_t = inf
    first_t = inf
    for i in range(count):
        t, i0, i1, frac, alpha, seen = sample(density, lo, hi, scale, origins, directions, near, far, step, occ,
                                              block, use_occ, n, k0 + i)
        if t >= far[n]:
            break
        if seen:
            w = t_left * alpha
            opacity += w
            if w > best:
                best = w
                best_t = t
            t_left *= one - alpha
            if t_left < gamma and first_t == inf:
                first_t = t
            if t_left < stop:
                break
    out[0, n] = t_left
    out[1, n] = opacity
    out[2, n] = best_t
    out[3, n] = best
    out[4, n] = first_t


@wp.kernel
def _forward(
    density: wp.array4d(dtype=Any),
    values: wp.array4d(dtype=Any),
    channels: int,
    lo: Any,
    hi: Any,
    scale: Any,
    origins: wp.array2d(dtype=Any),
    directions: wp.array2d(dtype=Any),
    near: wp.array(dtype=Any),
    far: wp.array(dtype=Any),
    step: Any,
    occ: wp.array3d(dtype=wp.uint8),
    block: int,
    use_occ: int,
    depths: int,
    image: wp.array2d(dtype=Any),
    opacity: wp.array(dtype=Any),
):
    b, n = wp.tid()
    one = density.dtype(1.0)
    k0, count = sample_range(origins, directions, near, far, lo, hi, step, n)
    t_left = one
    op = density.dtype(0.0)
    m1 = density.dtype(0.0)  # Σ w t, Σ w t² (with depths, by block 0)
    m2 = density.dtype(0.0)
    acc = wp.vector(length=CB, dtype=density.dtype)
    for i in range(count):
        t, i0, i1, frac, alpha, seen = sample(density, lo, hi, scale, origins, directions, near, far, step, occ,
                                              block, use_occ, n, k0 + i)
        if t >= far[n]:
            break
        if seen:
            w = t_left * alpha
            for q in range(CB):
                c = b * CB + q
                if c < channels:
                    acc[q] += w * trilerp(values, c, i0, i1, frac)
            if depths != 0:
                m1 += w * t
                m2 += w * t * t
            op += w
            t_left *= one - alpha
            if t_left < density.dtype(_T_STOP):
                break
    for q in range(CB):
        c = b * CB + q
        if c < channels:
            image[c, n] = acc[q]
    if b == 0:
        opacity[n] = op
        if depths != 0:
            image[channels, n] = m1
            image[channels + 1, n] = m2


@wp.kernel
def _backward(
    density: wp.array4d(dtype=Any),
    values: wp.array4d(dtype=Any),
    channels: int,
    lo: Any,
    hi: Any,
    scale: Any,
    origins: wp.array2d(dtype=Any),
    directions: wp.array2d(dtype=Any),
    near: wp.array(dtype=Any),
    far: wp.array(dtype=Any),
    step: Any,
    occ: wp.array3d(dtype=wp.uint8),
    block: int,
    use_occ: int,
    depths: int,
    image: wp.array2d(dtype=Any),
    opacity: wp.array(dtype=Any),
    g_image: wp.array2d(dtype=Any),
    g_opacity: wp.array(dtype=Any),
    g_density: wp.array4d(dtype=Any),
    g_values: wp.array4d(dtype=Any),
):
    n = wp.tid()
    total = g_opacity[n] * opacity[n]  # Σ_k w_k gv_k, from the forward's outputs
    for c in range(channels + 2 * depths):
        total += g_image[c, n] * image[c, n]
    one = density.dtype(1.0)
    k0, count = sample_range(origins, directions, near, far, lo, hi, step, n)
    t_left = one
    prefix = density.dtype(0.0)
    for i in range(count):
        t, i0, i1, frac, alpha, seen = sample(density, lo, hi, scale, origins, directions, near, far, step, occ,
                                              block, use_occ, n, k0 + i)
        if t >= far[n]:
            break
        if seen:
            w = t_left * alpha
            gv = g_opacity[n]
            for c in range(channels):
                gv += g_image[c, n] * trilerp(values, c, i0, i1, frac)
            if depths != 0:  # the depth channels' values: the sample's t and t²
                gv += g_image[channels, n] * t + g_image[channels + 1, n] * t * t
            prefix += w * gv
            t_next = t_left * (one - alpha)
            splat(g_density, 0, i0, i1, frac, step * (t_next * gv - (total - prefix)))
            for c in range(channels):
                splat(g_values, c, i0, i1, frac, w * g_image[c, n])
            t_left = t_next
            if t_left < density.dtype(_T_STOP):
                break


@wp.kernel
def _samples(
    density: wp.array4d(dtype=Any),
    lo: Any,
    hi: Any,
    scale: Any,
    origins: wp.array2d(dtype=Any),
    directions: wp.array2d(dtype=Any),
    near: wp.array(dtype=Any),
    far: wp.array(dtype=Any),
    step: Any,
    min_weight: Any,
    occ: wp.array3d(dtype=wp.uint8),
    block: int,
    use_occ: int,
    write: int,
    counts: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int64),
    ray_out: wp.array(dtype=wp.int64),
    voxel_out: wp.array(dtype=wp.int64),
    weight_out: wp.array(dtype=Any),
    depth_out: wp.array(dtype=Any),
):
    """Pass 1 (``write`` 0): ray ``n``'s number of entries into ``counts``. Pass 2: its entries from
    ``offsets[n]`` on (the outputs of pass 1 are 1-element stand-ins, never written)."""
    n = wp.tid()
    one = density.dtype(1.0)
    k0, count = sample_range(origins, directions, near, far, lo, hi, step, n)
    t_left = one
    m = wp.int64(0)
    at = wp.int64(0)
    if write != 0:
        at = offsets[n]
    ny = wp.int64(density.shape[2])
    nz = wp.int64(density.shape[3])
    for i in range(count):
        t, i0, i1, frac, alpha, seen = sample(density, lo, hi, scale, origins, directions, near, far, step, occ,
                                              block, use_occ, n, k0 + i)
        if t >= far[n]:
            break
        if seen:
            w = t_left * alpha
            for dx in range(2):
                for dy in range(2):
                    for dz in range(2):
                        v, b = tap(i0, i1, frac, one, dx, dy, dz)
                        e = w * b
                        if e > min_weight:
                            if write != 0 and m < wp.int64(counts[n]):  # never past the ray's counted slots
                                ray_out[at + m] = wp.int64(n)
                                voxel_out[at + m] = (wp.int64(v[0]) * ny + wp.int64(v[1])) * nz + wp.int64(v[2])
                                weight_out[at + m] = e
                                depth_out[at + m] = t
                            m += wp.int64(1)
            t_left *= one - alpha
            if t_left <= min_weight:  # every later entry weighs at most T: none is kept
                break
    if write == 0:
        counts[n] = wp.int32(m)


@wp.func
def tv_term(x: wp.array4d(dtype=Any), a: int, b: int, c: int, d: int, axis: int, scale: Any):
    """One axis's share of element (a, b, c, d)'s TV gradient: ``scale · (clamp(v − left) − clamp(right − v))``."""
    one = x.dtype(1.0)
    v = x[a, b, c, d]
    i = wp.vec4i(a, b, c, d)
    g = x.dtype(0.0)
    if i[axis] > 0:
        i[axis] = i[axis] - 1
        g += scale * wp.clamp(v - x[i[0], i[1], i[2], i[3]], -one, one)
        i[axis] = i[axis] + 1
    if i[axis] < x.shape[axis] - 1:
        i[axis] = i[axis] + 1
        g -= scale * wp.clamp(x[i[0], i[1], i[2], i[3]] - v, -one, one)
    return g


@wp.kernel
def _tv(x: wp.array4d(dtype=Any), grad: wp.array4d(dtype=Any), scales: Any, first: int):
    a, b, c, d = wp.tid()
    a += first
    g = x.dtype(0.0)
    for axis in range(4):
        if scales[axis] != x.dtype(0.0):
            g += tv_term(x, a, b, c, d, axis, scales[axis])
    grad[a, b, c, d] = grad[a, b, c, d] + g


def _declare():
    """float32 and float64 overloads: the box vectors and scalars take the arrays' float type."""
    for dt in (wp.float32, wp.float64):
        v3 = wp.types.vector(3, dt)
        box = {"lo": v3, "hi": v3, "scale": v3, "step": dt}
        rays = {"origins": wp.array2d(dtype=dt), "directions": wp.array2d(dtype=dt), "near": wp.array(dtype=dt),
                "far": wp.array(dtype=dt)}
        grids = {"density": wp.array4d(dtype=dt), "values": wp.array4d(dtype=dt)}
        wp.overload(_march, {"density": grids["density"], **box, **rays, "gamma": dt, "out": wp.array2d(dtype=dt)})
        wp.overload(_forward, {**grids, **box, **rays, "image": wp.array2d(dtype=dt), "opacity": wp.array(dtype=dt)})
        wp.overload(_backward, {**grids, **box, **rays, "image": wp.array2d(dtype=dt),
                                "opacity": wp.array(dtype=dt), "g_image": wp.array2d(dtype=dt),
                                "g_opacity": wp.array(dtype=dt), "g_density": wp.array4d(dtype=dt),
                                "g_values": wp.array4d(dtype=dt)})
        wp.overload(_samples, {"density": grids["density"], **box, **rays, "min_weight": dt,
                               "weight_out": wp.array(dtype=dt), "depth_out": wp.array(dtype=dt)})
        wp.overload(_tv, {"x": wp.array4d(dtype=dt), "grad": wp.array4d(dtype=dt),
                          "scales": wp.types.vector(4, dt)})


_declare()


def _box(density, lo, hi):
    """``lo``, ``hi``, ``scale`` as Warp vectors of the density's float type (scale rounded once, as the twin's)."""
    v3 = wp.types.vector(3, common.WP_FLOAT[density.dtype])
    return v3(*lo), v3(*hi), v3(*cell_scale(tuple(density.shape), lo, hi))


def _occupancy(occupancy, like):
    """``(occ, block, use_occ)`` kernel arguments; a 1-voxel stand-in (never read) without occupancy."""
    if occupancy is None:
        return torch.ones((1, 1, 1), dtype=torch.uint8, device=like.device), 1, 0
    return occupancy.occupied, occupancy.block, 1


def grid_march(density, lo, hi, origins, directions, near, far, step, gamma, occupancy):
    common.init(density.device)
    out = density.new_empty((5, origins.shape[0]))  # the kernel writes every ray: no fill pass
    f = common.WP_FLOAT[density.dtype]
    args = [density.unsqueeze(0), *_box(density, lo, hi), origins, directions, near, far, f(step), f(gamma),
            *_occupancy(occupancy, density), out]
    common.launch(_march, (origins.shape[0],), args, density.device)
    return tuple(out)


def _args(density, values, lo, hi, origins, directions, near, far, step, occupancy, depths):
    """The arguments the forward and backward kernels share."""
    f = common.WP_FLOAT[density.dtype]
    return [density.unsqueeze(0), values, values.shape[0], *_box(density, lo, hi), origins, directions, near, far,
            f(step), *_occupancy(occupancy, density), int(bool(depths))]


def _composite(density, values, lo, hi, origins, directions, near, far, step, occupancy, depths):
    c, n = values.shape[0], origins.shape[0]
    image = density.new_empty((c + 2 * bool(depths), n))  # the kernel writes every ray: no fill pass
    opacity = density.new_empty(n)
    blocks = max((c + CB - 1) // CB, 1)
    args = _args(density, values, lo, hi, origins, directions, near, far, step, occupancy, depths)
    common.launch(_forward, (blocks, n), [*args, image, opacity], density.device)
    return image, opacity


def _composite_backward(density, values, lo, hi, origins, directions, near, far, step, occupancy, depths, g_image,
                        g_opacity, image, opacity):
    g_density = torch.zeros_like(density)  # atomic scatter-adds
    g_values = torch.zeros_like(values)  # the values' strides (Warp indexes any): a channels-last view stays one
    args = _args(density, values, lo, hi, origins, directions, near, far, step, occupancy, depths)
    common.launch(_backward, (origins.shape[0],),
                  [*args, image, opacity, g_image, g_opacity, g_density.unsqueeze(0), g_values], density.device)
    return g_density, g_values


GridCompositeFunction, grid_composite = _autograd.differentiable(
    "Warp", "grid_composite", COMPOSITE_ARGS, common.init, _composite, _composite_backward, saves_outputs=True
)


def grid_samples(density, lo, hi, origins, directions, near, far, step, min_weight, occupancy):
    common.init(density.device)
    f = common.WP_FLOAT[density.dtype]
    n = origins.shape[0]
    args = [density.unsqueeze(0), *_box(density, lo, hi), origins, directions, near, far, f(step), f(min_weight),
            *_occupancy(occupancy, density)]
    return counted_entries(density, n, lambda write, *out: common.launch(_samples, (n,), [*args, int(write), *out],
                                                                          density.device))


def total_variation_grad(x, grad, scales, first, last):
    common.init(x.device)
    v4 = wp.types.vector(4, common.WP_FLOAT[x.dtype])
    common.launch(_tv, (last - first, *x.shape[1:]), [x, grad, v4(*scales), first], x.device)
