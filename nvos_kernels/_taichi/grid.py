"""Taichi grid family: ray marching through a dense world-space voxel grid (CPU and CUDA).

Same signatures and results as :mod:`nvos_kernels._torch.grid` (conventions:
:mod:`nvos_kernels.grid`), within ``T_STOP · max|values|``: a ray stops once its transmittance
falls below :data:`.common.T_STOP` (``grid_march``: and below ``gamma``). One thread per ray
(and, in the composite's forward, per block of ``CB`` channels) clips the ray to the box, then
walks its samples front to back; a sample in an empty block of the occupancy grid reads nothing.

Backward of the composite (behind the module-level :class:`GridCompositeFunction`): with
``gv_k = g_opacity + Σ_c g_image[c] v_c(x_k)``, ``T_{k+1} = T_k (1 − α_k)``,

    ∂L/∂σ_k = step · (T_{k+1} gv_k − R_k),   R_k = Σ_{m>k} w_m gv_m,   ∂L/∂v_c(x_k) = w_k g_image[c],

scattered to the sample's eight trilinear taps with atomic adds. One thread per ray walks its
samples once, subtracting the running prefix from the total: ``R_k = total − Σ_{m<=k} w_m gv_m``
with ``total = Σ_k w_k gv_k = g_opacity · opacity + Σ_c g_image[c] · image[c]`` taken from the
forward's outputs (no per-sample scratch, no division by ``1 − α``, no second walk; ``R`` ends at 0
up to rounding). The walk stops where the forward does: what lies behind contributes ``< T_STOP``
to any gradient (in density form an opaque sample's gradient carries its own ``T_{k+1}``).
Values stored channels last (:func:`nvos_kernels._validate.is_channels_last`) are read and their
gradient written as (X, Y, Z, C) arrays: a sample's channels share cache lines.

``grid_samples`` (the composite's sparse entries) is one kernel compiled twice: pass 1 walks each
ray and counts its taps of ``w_k · b > min_weight``, pass 2 walks it again and writes them from the
ray's offset (the exclusive prefix sum of the counts, ``torch.cumsum``), so entries come ray-major,
front to back, without atomics or scratch. A ray stops once ``T ≤ min_weight`` (no later entry can
exceed it: exact, unlike ``T_STOP``).

``total_variation_grad``: one thread per element of the (A, B, C, D) array adds its own clamped
differences to its six neighbours (no atomics).
"""

import taichi as ti
import torch

from .. import _autograd
from .. import _validate as check
from .._torch.grid import COMPOSITE_ARGS, MAX_SAMPLES, cell_scale, counted_entries
from . import common
from .common import T_STOP

#: Channels per thread in the composite's forward pass (accumulators held in registers).
CB = 4


@common.cached_per_dtype
def _kernels(dt):
    vec3 = ti.types.vector(3, dt)
    inf = ti.math.inf

    @ti.func
    def ray_box(o, d, lo, hi):
        """``(t_in, t_out)`` of the ray against the box (a miss: ``t_in > t_out``), as the twin's slab test."""
        t_in = ti.cast(-inf, dt)
        t_out = ti.cast(inf, dt)
        for a in ti.static(range(3)):
            if d[a] == 0:
                if o[a] < lo[a] or o[a] > hi[a]:
                    t_in = ti.cast(inf, dt)
            else:
                ta = (lo[a] - o[a]) / d[a]
                tb = (hi[a] - o[a]) / d[a]
                t_in = ti.max(t_in, ti.min(ta, tb))
                t_out = ti.min(t_out, ti.max(ta, tb))
        return t_in, t_out

    @ti.func
    def sample_range(o, d, lo, hi, near, far, step):
        """First sample and count covering the box (:func:`nvos_kernels._torch.grid.sample_range`)."""
        t_in, t_out = ray_box(o, d, lo, hi)
        start = ti.max(t_in, near)
        end = ti.min(far, t_out + step)
        k0 = 0
        count = 0
        if t_out >= start and far > near:
            a = ti.min((start - near) / step - 0.5, MAX_SAMPLES)
            b = ti.min((end - near) / step - 0.5, MAX_SAMPLES)
            k0 = ti.max(ti.cast(ti.floor(a), ti.i32), 1) - 1
            count = ti.max(ti.cast(ti.ceil(b), ti.i32) + 1 - k0, 0)
        return k0, count

    @ti.func
    def taps(x, lo, hi, scale, shape):
        """Taps of point ``x`` as the twin's ``taps``: voxel indices and weights per axis (3 × 2, low then
        high), and ``inside``."""
        inside = True
        index = ti.Matrix.zero(ti.i32, 3, 2)
        weight = ti.Matrix.zero(dt, 3, 2)
        for a in ti.static(range(3)):
            inside = inside and x[a] >= lo[a] and x[a] <= hi[a]
            f = ti.min(ti.max((x[a] - lo[a]) * scale[a] - 0.5, 0), shape[a] - 1)
            fl = ti.floor(f)
            index[a, 0] = ti.cast(fl, ti.i32)
            index[a, 1] = ti.min(index[a, 0] + 1, shape[a] - 1)
            weight[a, 0] = 1 - (f - fl)
            weight[a, 1] = f - fl
        return index, weight, inside

    @ti.func
    def trilerp(grid: ti.template(), c, index, weight, last: ti.template() = False):
        """``grid[c]`` of a (C, X, Y, Z) array (``last``: of an (X, Y, Z, C) one) at the taps, in the twin's tap
        order."""
        s = ti.cast(0, dt)
        for dx in ti.static(range(2)):
            for dy in ti.static(range(2)):
                for dz in ti.static(range(2)):
                    w = weight[0, dx] * weight[1, dy] * weight[2, dz]
                    if ti.static(last):
                        s += w * grid[index[0, dx], index[1, dy], index[2, dz], c]
                    else:
                        s += w * grid[c, index[0, dx], index[1, dy], index[2, dz]]
        return s

    @ti.func
    def splat(grid: ti.template(), c, index, weight, g, last: ti.template() = False):
        """Adjoint of :func:`trilerp`: atomically add each tap's weight times ``g`` to ``grid[c]``."""
        for dx in ti.static(range(2)):
            for dy in ti.static(range(2)):
                for dz in ti.static(range(2)):
                    w = weight[0, dx] * weight[1, dy] * weight[2, dz]
                    if w != 0:
                        if ti.static(last):
                            grid[index[0, dx], index[1, dy], index[2, dz], c] += w * g
                        else:
                            grid[c, index[0, dx], index[1, dy], index[2, dz]] += w * g

    @ti.func
    def occupied(occ: ti.template(), use_occ: ti.template(), block, index):
        """Whether the block of the lower taps may hold density (always, without occupancy)."""
        ok = True
        if ti.static(use_occ):
            ok = occ[index[0, 0] // block, index[1, 0] // block, index[2, 0] // block] != 0
        return ok

    @ti.func
    def ray(origins: ti.template(), directions: ti.template(), n):
        return vec3(origins[n, 0], origins[n, 1], origins[n, 2]), vec3(
            directions[n, 0], directions[n, 1], directions[n, 2]
        )

    @ti.func
    def sample(density: ti.template(), lo, hi, scale, o, d, near, far, step, occ: ti.template(), block,
               use_occ: ti.template(), k):
        """Sample ``k`` of a ray: its depth, its taps, its alpha and whether it was read (before ``far``,
        inside the box, in an occupied block; else alpha is 0)."""
        shape = ti.Vector([density.shape[1], density.shape[2], density.shape[3]])
        t = near + (ti.cast(k, dt) + 0.5) * step
        index, weight, inside = taps(o + t * d, lo, hi, scale, shape)
        seen = t < far and inside and occupied(occ, use_occ, block, index)
        alpha = ti.cast(0, dt)
        if seen:
            alpha = 1 - ti.exp(-trilerp(density, 0, index, weight) * step)
        return t, index, weight, alpha, seen

    @ti.kernel
    def march(
        density: ti.types.ndarray(dtype=dt, ndim=4),
        lo: vec3,
        hi: vec3,
        scale: vec3,
        origins: ti.types.ndarray(dtype=dt, ndim=2),
        directions: ti.types.ndarray(dtype=dt, ndim=2),
        near: ti.types.ndarray(dtype=dt, ndim=1),
        far: ti.types.ndarray(dtype=dt, ndim=1),
        step: dt,
        gamma: dt,
        occ: ti.types.ndarray(dtype=ti.u8, ndim=3),
        block: ti.i32,
        use_occ: ti.template(),
        out: ti.types.ndarray(dtype=dt, ndim=2),
    ):
        stop = ti.min(ti.cast(T_STOP, dt), gamma)
        for n in range(origins.shape[0]):
            o, d = ray(origins, directions, n)
            k0, count = sample_range(o, d, lo, hi, near[n], far[n], step)
            t_left = ti.cast(1, dt)
            opacity = ti.cast(0, dt)
            best = ti.cast(0, dt)
            best_t = ti.cast(inf, dt)
            first_t = ti.cast(inf, dt)
            for i in range(count):
                t, index, weight, alpha, seen = sample(density, lo, hi, scale, o, d, near[n], far[n], step, occ,
                                                       block, use_occ, k0 + i)
                if t >= far[n]:
                    break
                if seen:
                    w = t_left * alpha
                    opacity += w
                    if w > best:
                        best = w
                        best_t = t
                    t_left *= 1 - alpha
                    if t_left < gamma and first_t == inf:
                        first_t = t
                    if t_left < stop:
                        break
            out[0, n] = t_left
            out[1, n] = opacity
            out[2, n] = best_t
            out[3, n] = best
            out[4, n] = first_t

    @ti.kernel
    def forward(
        density: ti.types.ndarray(dtype=dt, ndim=4),
        values: ti.types.ndarray(dtype=dt, ndim=4),
        channels: ti.i32,
        lo: vec3,
        hi: vec3,
        scale: vec3,
        origins: ti.types.ndarray(dtype=dt, ndim=2),
        directions: ti.types.ndarray(dtype=dt, ndim=2),
        near: ti.types.ndarray(dtype=dt, ndim=1),
        far: ti.types.ndarray(dtype=dt, ndim=1),
        step: dt,
        occ: ti.types.ndarray(dtype=ti.u8, ndim=3),
        block: ti.i32,
        use_occ: ti.template(),
        last: ti.template(),
        depths: ti.template(),
        image: ti.types.ndarray(dtype=dt, ndim=2),
        opacity: ti.types.ndarray(dtype=dt, ndim=1),
    ):
        blocks = ti.max((channels + CB - 1) // CB, 1)
        for b, n in ti.ndrange(blocks, origins.shape[0]):
            o, d = ray(origins, directions, n)
            k0, count = sample_range(o, d, lo, hi, near[n], far[n], step)
            t_left = ti.cast(1, dt)
            op = ti.cast(0, dt)
            acc = ti.Vector.zero(dt, CB)
            moments = ti.Vector.zero(dt, 2)  # Σ w t, Σ w t² (with depths, by block 0)
            for i in range(count):
                t, index, weight, alpha, seen = sample(density, lo, hi, scale, o, d, near[n], far[n], step, occ,
                                                       block, use_occ, k0 + i)
                if t >= far[n]:
                    break
                if seen:
                    w = t_left * alpha
                    for q in ti.static(range(CB)):
                        if b * CB + q < channels:
                            acc[q] += w * trilerp(values, b * CB + q, index, weight, last)
                    if ti.static(depths):
                        moments += w * ti.Vector([t, t * t])
                    op += w
                    t_left *= 1 - alpha
                    if t_left < T_STOP:
                        break
            for q in ti.static(range(CB)):
                if b * CB + q < channels:
                    image[b * CB + q, n] = acc[q]
            if b == 0:
                opacity[n] = op
                if ti.static(depths):
                    image[channels, n] = moments[0]
                    image[channels + 1, n] = moments[1]

    @ti.kernel
    def backward(
        density: ti.types.ndarray(dtype=dt, ndim=4),
        values: ti.types.ndarray(dtype=dt, ndim=4),
        channels: ti.i32,
        lo: vec3,
        hi: vec3,
        scale: vec3,
        origins: ti.types.ndarray(dtype=dt, ndim=2),
        directions: ti.types.ndarray(dtype=dt, ndim=2),
        near: ti.types.ndarray(dtype=dt, ndim=1),
        far: ti.types.ndarray(dtype=dt, ndim=1),
        step: dt,
        occ: ti.types.ndarray(dtype=ti.u8, ndim=3),
        block: ti.i32,
        use_occ: ti.template(),
        last: ti.template(),
        depths: ti.template(),
        image: ti.types.ndarray(dtype=dt, ndim=2),
        opacity: ti.types.ndarray(dtype=dt, ndim=1),
        g_image: ti.types.ndarray(dtype=dt, ndim=2),
        g_opacity: ti.types.ndarray(dtype=dt, ndim=1),
        g_density: ti.types.ndarray(dtype=dt, ndim=4),
        g_values: ti.types.ndarray(dtype=dt, ndim=4),
    ):
        for n in range(origins.shape[0]):
            total = g_opacity[n] * opacity[n]  # Σ_k w_k gv_k, from the forward's outputs
            for c in range(channels + 2 * ti.static(depths)):
                total += g_image[c, n] * image[c, n]
            o, d = ray(origins, directions, n)
            k0, count = sample_range(o, d, lo, hi, near[n], far[n], step)
            t_left = ti.cast(1, dt)
            prefix = ti.cast(0, dt)
            for i in range(count):
                t, index, weight, alpha, seen = sample(density, lo, hi, scale, o, d, near[n], far[n], step, occ,
                                                       block, use_occ, k0 + i)
                if t >= far[n]:
                    break
                if seen:
                    w = t_left * alpha
                    gv = g_opacity[n]
                    for c in range(channels):
                        gv += g_image[c, n] * trilerp(values, c, index, weight, last)
                    if ti.static(depths):  # the depth channels' values: the sample's t and t²
                        gv += g_image[channels, n] * t + g_image[channels + 1, n] * t * t
                    prefix += w * gv
                    t_next = t_left * (1 - alpha)
                    splat(g_density, 0, index, weight, step * (t_next * gv - (total - prefix)))
                    for c in range(channels):
                        splat(g_values, c, index, weight, w * g_image[c, n], last)
                    t_left = t_next
                    if t_left < T_STOP:
                        break

    @ti.kernel
    def samples(
        density: ti.types.ndarray(dtype=dt, ndim=4),
        lo: vec3,
        hi: vec3,
        scale: vec3,
        origins: ti.types.ndarray(dtype=dt, ndim=2),
        directions: ti.types.ndarray(dtype=dt, ndim=2),
        near: ti.types.ndarray(dtype=dt, ndim=1),
        far: ti.types.ndarray(dtype=dt, ndim=1),
        step: dt,
        min_weight: dt,
        occ: ti.types.ndarray(dtype=ti.u8, ndim=3),
        block: ti.i32,
        use_occ: ti.template(),
        write: ti.template(),
        counts: ti.types.ndarray(dtype=ti.i32, ndim=1),
        offsets: ti.types.ndarray(dtype=ti.i64, ndim=1),
        ray_out: ti.types.ndarray(dtype=ti.i64, ndim=1),
        voxel_out: ti.types.ndarray(dtype=ti.i64, ndim=1),
        weight_out: ti.types.ndarray(dtype=dt, ndim=1),
        depth_out: ti.types.ndarray(dtype=dt, ndim=1),
    ):
        """Pass 1 (``write`` False): each ray's number of entries into ``counts``. Pass 2: its entries from
        ``offsets[n]`` on (the outputs of pass 1 are 1-element stand-ins, never written)."""
        for n in range(origins.shape[0]):
            o, d = ray(origins, directions, n)
            k0, count = sample_range(o, d, lo, hi, near[n], far[n], step)
            t_left = ti.cast(1, dt)
            m = ti.cast(0, ti.i64)
            at = ti.cast(0, ti.i64)
            if ti.static(write):
                at = offsets[n]
            for i in range(count):
                t, index, weight, alpha, seen = sample(density, lo, hi, scale, o, d, near[n], far[n], step, occ,
                                                       block, use_occ, k0 + i)
                if t >= far[n]:
                    break
                if seen:
                    w = t_left * alpha
                    for dx in ti.static(range(2)):
                        for dy in ti.static(range(2)):
                            for dz in ti.static(range(2)):
                                e = w * (weight[0, dx] * weight[1, dy] * weight[2, dz])
                                if e > min_weight:
                                    # the write pass is compiled apart from the count and may round a weight at
                                    # min_weight the other way: it never writes past the ray's counted slots
                                    if ti.static(write) and m < counts[n]:
                                        ix = ti.cast(index[0, dx], ti.i64)
                                        iy = ti.cast(index[1, dy], ti.i64)
                                        iz = ti.cast(index[2, dz], ti.i64)
                                        ray_out[at + m] = n
                                        voxel_out[at + m] = (ix * density.shape[2] + iy) * density.shape[3] + iz
                                        weight_out[at + m] = e
                                        depth_out[at + m] = t
                                    m += 1
                    t_left *= 1 - alpha
                    if t_left <= min_weight:  # every later entry weighs at most T: none is kept
                        break
            if ti.static(not write):
                counts[n] = ti.cast(m, ti.i32)

    return march, forward, backward, samples


def _box(dt, lo, hi, shape):
    """The kernels' ``lo``, ``hi``, ``scale`` vectors (scale rounded once from float64, as the twin's)."""
    vec3 = ti.types.vector(3, dt)
    return vec3(*lo), vec3(*hi), vec3(*cell_scale(shape, lo, hi))


def _occupancy(occupancy, like):
    """``(occ, block, use_occ)`` kernel arguments; a 1-voxel stand-in (never read) without occupancy."""
    if occupancy is None:
        return _no_occupancy(like.device), 1, False
    return occupancy.occupied.view(torch.uint8), occupancy.block, True


def _no_occupancy(device):
    return torch.ones((1, 1, 1), dtype=torch.uint8, device=device)


def grid_march(density, lo, hi, origins, directions, near, far, step, gamma, occupancy):
    common.init(density.device)
    dt = common.ti_dtype(density)
    out = density.new_empty((5, origins.shape[0]))  # the kernel writes every ray: no fill pass
    occ, block, use_occ = _occupancy(occupancy, density)
    _kernels(dt)[0](
        density.unsqueeze(0), *_box(dt, lo, hi, density.shape), origins, directions, near, far, step, gamma,
        occ, block, use_occ, out,
    )
    return tuple(out)


def _layout(values: torch.Tensor) -> tuple[torch.Tensor, bool]:
    """The array a kernel indexes for ``values`` (or their gradient) and whether it is (X, Y, Z, C)."""
    if check.is_channels_last(values):
        return values.permute(1, 2, 3, 0), True
    return values.contiguous(), False


def _args(density, values, lo, hi, origins, directions, near, far, step, occupancy, depths):
    """The arguments the forward and backward kernels share (the last two: whether the values are (X, Y, Z, C),
    whether the depth channels are composited)."""
    dt = common.ti_dtype(density)
    c = values.shape[0]
    values_k, last = _layout(values) if c > 0 else (density.new_zeros((1, 1, 1, 1)), False)  # no channels: unread
    occ, block, use_occ = _occupancy(occupancy, density)
    box = _box(dt, lo, hi, density.shape)
    return dt, [density.unsqueeze(0), values_k, c, *box, origins, directions, near, far, step, occ, block, use_occ,
                last, bool(depths)]


def _forward(density, values, lo, hi, origins, directions, near, far, step, occupancy, depths):
    dt, args = _args(density, values, lo, hi, origins, directions, near, far, step, occupancy, depths)
    rows, n = values.shape[0] + 2 * bool(depths), origins.shape[0]
    image = density.new_empty((rows, n))  # the kernel writes every ray: no fill pass
    opacity = density.new_empty(n)
    image_k = image if rows > 0 else density.new_zeros((1, 1))
    _kernels(dt)[1](*args, image_k, opacity)
    return image, opacity


def _backward(density, values, lo, hi, origins, directions, near, far, step, occupancy, depths, g_image, g_opacity,
              image, opacity):
    dt, args = _args(density, values, lo, hi, origins, directions, near, far, step, occupancy, depths)
    c = values.shape[0]
    g_density = torch.zeros_like(density)  # atomic scatter-adds
    g_values = torch.zeros_like(values)  # the values' layout (zeros_like keeps a permuted view's strides)
    rows = image.shape[0]
    g_image_k, image_k = (g_image, image) if rows > 0 else (density.new_zeros((1, 1)), density.new_zeros((1, 1)))
    g_values_k = _layout(g_values)[0] if c > 0 else density.new_zeros((1, 1, 1, 1))
    _kernels(dt)[2](*args, image_k, opacity, g_image_k, g_opacity, g_density.unsqueeze(0), g_values_k)
    return g_density, g_values


GridCompositeFunction, grid_composite = _autograd.differentiable(
    "Taichi", "grid_composite", COMPOSITE_ARGS, common.init, _forward, _backward, saves_outputs=True
)


def grid_samples(density, lo, hi, origins, directions, near, far, step, min_weight, occupancy):
    common.init(density.device)
    dt = common.ti_dtype(density)
    occ, block, use_occ = _occupancy(occupancy, density)
    args = [density.unsqueeze(0), *_box(dt, lo, hi, density.shape), origins, directions, near, far, step,
            min_weight, occ, block, use_occ]
    kernel = _kernels(dt)[3]
    return counted_entries(density, origins.shape[0], lambda write, *out: kernel(*args, write, *out))


@common.cached_per_dtype
def _tv_kernel(dt):
    vec4 = ti.types.vector(4, dt)

    @ti.func
    def element(x: ti.template(), grad: ti.template(), scales, i):
        """Add element ``i``'s clamped differences to its neighbours along every axis of non-zero scale."""
        g = ti.cast(0, dt)
        v = x[i]
        for axis in ti.static(range(4)):
            if scales[axis] != 0:
                e = ti.Vector.unit(4, axis, ti.i32)
                if i[axis] > 0:
                    g += scales[axis] * ti.math.clamp(v - x[i - e], -1.0, 1.0)
                if i[axis] < x.shape[axis] - 1:
                    g -= scales[axis] * ti.math.clamp(x[i + e] - v, -1.0, 1.0)
        grad[i] += g

    @ti.kernel
    def tv(x: ti.types.ndarray(dtype=dt, ndim=4), grad: ti.types.ndarray(dtype=dt, ndim=4), scales: vec4,
           first: ti.i32, last: ti.i32, serial_inner: ti.template()):
        if ti.static(serial_inner):  # CPU: a thread walks the innermost axis (no index decoding, vectorised)
            for a, b, c in ti.ndrange((first, last), x.shape[1], x.shape[2]):
                for d in range(x.shape[3]):
                    element(x, grad, scales, ti.Vector([a, b, c, d]))
        else:  # GPU: a thread an element, neighbours in a warp reading neighbouring addresses
            for a, b, c, d in ti.ndrange((first, last), x.shape[1], x.shape[2], x.shape[3]):
                element(x, grad, scales, ti.Vector([a, b, c, d]))

    return tv


def total_variation_grad(x, grad, scales, first, last):
    common.init(x.device)
    dt = common.ti_dtype(x)
    _tv_kernel(dt)(x, grad, ti.types.vector(4, dt)(*scales), first, last, common.taichi_arch() == "cpu")
