"""Torch twin of the grid family: ray marching through a dense world-space voxel grid.

Every ray's samples at once (rays × samples tensors), in chunks of rays of at most
``SAMPLES_PER_CHUNK`` samples so that memory stays bounded; differentiable by autograd. The
conventions are :mod:`nvos_kernels.grid`'s. Each ray marches only the samples that can lie in
the box (:func:`sample_range`): the others sample zero density, so leaving them out changes
nothing.
"""

from __future__ import annotations

import math

import torch

from .march import exclusive_transmittance

#: Rays × samples (× channels) per chunk, by device type: ~100 bytes each in flight (more under autograd),
#: so ~0.2 GB on the CPU; on a GPU larger chunks keep the launches few (a 512³ grid's 1008×756 rays in ~160).
SAMPLES_PER_CHUNK = {"cpu": 1 << 21, "cuda": 1 << 24}

#: The arguments of every backend's ``grid_composite`` (and ``_autograd.differentiable``'s names for them).
COMPOSITE_ARGS = ("density", "values", "lo", "hi", "origins", "directions", "near", "far", "step", "occupancy",
                  "depths")

#: Sample indices are clamped below this before conversion to integers (the kernels use int32).
MAX_SAMPLES = float(1 << 30)


def ray_box(lo, hi, origins: torch.Tensor, directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Slab test: ``(t_in, t_out)`` (N,) of each ray against the box; a miss has ``t_in > t_out``.

    An axis the ray runs parallel to (direction component exactly 0) leaves the interval open
    when the origin lies within that slab and empties it (``t_in = inf``) otherwise.
    """
    lo = origins.new_tensor(lo)
    hi = origins.new_tensor(hi)
    zero = directions == 0
    d = torch.where(zero, torch.ones_like(directions), directions)
    ta, tb = (lo - origins) / d, (hi - origins) / d
    near, far = torch.minimum(ta, tb), torch.maximum(ta, tb)
    within = (origins >= lo) & (origins <= hi)
    inf = torch.full_like(near, math.inf)
    near = torch.where(zero, torch.where(within, -inf, inf), near)
    far = torch.where(zero, torch.where(within, inf, -inf), far)
    return near.amax(dim=1), far.amin(dim=1)


def sample_range(lo, hi, origins, directions, near, far, step) -> tuple[torch.Tensor, torch.Tensor]:
    """``(k0, count)`` (N,) int64: samples ``k0 .. k0 + count - 1`` cover every sample inside the box.

    Generous by a sample or two at either end (so that rounding never drops one); samples with
    ``t_k >= far`` are left to the caller.
    """
    t_in, t_out = ray_box(lo, hi, origins, directions)
    start = torch.maximum(t_in, near)
    end = torch.minimum(far, t_out + step)
    hit = (t_out >= start) & (far > near)
    a = ((start - near) / step - 0.5).clamp(max=MAX_SAMPLES)
    b = ((end - near) / step - 0.5).clamp(max=MAX_SAMPLES)
    k0 = torch.where(hit, torch.floor(a), 1.0).long().clamp(min=1) - 1
    k_end = torch.where(hit, torch.ceil(b), 0.0).long() + 1
    return k0, torch.where(hit, (k_end - k0).clamp(min=0), 0)


def taps(x: torch.Tensor, lo, hi, shape) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Trilinear taps of world points ``x`` (..., 3) in a grid of ``shape`` (X, Y, Z) over the box.

    Voxel ``i`` is centred at ``lo + (i + 0.5) (hi - lo) / n`` per axis. The continuous index
    ``f = (x - lo) · n / (hi - lo) - 0.5`` is clamped to ``[0, n - 1]`` (the outer half voxels
    take the edge voxels' values) and points outside the closed box sample zero.

    Returns:
        flat voxel indices (..., 8) and weights (..., 8) in tap order (x, y, z; low then high
        along each), ``inside`` (...) bool, and the lower taps (..., 3) int64.
    """
    n = torch.tensor(shape, device=x.device)
    lo_t = x.new_tensor(lo)
    scale = x.new_tensor(cell_scale(shape, lo, hi))
    inside = ((x >= lo_t) & (x <= x.new_tensor(hi))).all(dim=-1)
    f = torch.minimum(((x - lo_t) * scale - 0.5).clamp(min=0), (n - 1).to(x.dtype))
    i0 = torch.floor(f)
    frac = f - i0
    i0 = i0.long()
    i1 = torch.minimum(i0 + 1, n - 1)
    index, weight = [], []
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                ix, iy, iz = ((i1 if o else i0)[..., a] for a, o in enumerate((dx, dy, dz)))
                wx, wy, wz = ((frac[..., a] if o else 1 - frac[..., a]) for a, o in enumerate((dx, dy, dz)))
                index.append((ix * shape[1] + iy) * shape[2] + iz)
                weight.append(wx * wy * wz)
    return torch.stack(index, dim=-1), torch.stack(weight, dim=-1), inside, i0


def cell_scale(shape, lo, hi) -> tuple[float, float, float]:
    """Voxels per world unit along each axis, ``n / (hi - lo)``, in float64 (every backend rounds this once)."""
    return tuple(n / (b - a) for n, a, b in zip(shape, lo, hi, strict=True))


def trilinear(grid: torch.Tensor, index: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``grid`` (C, X, Y, Z) sampled at the taps: (C, ...)."""
    flat = grid.flatten(1)
    return (flat[:, index] * weight).sum(dim=-1)


def march_samples(density, lo, hi, origins, directions, near, far, step, occupancy):
    """Every sample of every ray, rays × samples, for one chunk of rays.

    Returns:
        ``t`` (R, K) depths, ``alpha`` (R, K) (zero for samples past ``far``, outside the box or
        in an empty block), ``index`` / ``weight`` (R, K, 8) trilinear taps, ``valid`` (R, K).
    """
    k0, count = sample_range(lo, hi, origins, directions, near, far, step)
    samples = int(count.max()) if count.numel() else 0
    j = torch.arange(samples, device=origins.device)
    t = near[:, None] + ((k0[:, None] + j).to(density.dtype) + 0.5) * step
    valid = (j < count[:, None]) & (t < far[:, None])
    x = origins[:, None, :] + t[..., None] * directions[:, None, :]
    if density.numel() == 0:  # no voxels: nothing to sample
        zeros = t.new_zeros((*t.shape, 8))
        return t, torch.zeros_like(t), zeros.long(), zeros, valid
    index, weight, inside, i0 = taps(x, lo, hi, tuple(density.shape))
    valid = valid & inside
    if occupancy is not None:
        b = i0 // occupancy.block
        nb = occupancy.occupied.shape
        valid = valid & occupancy.occupied.reshape(-1)[(b[..., 0] * nb[1] + b[..., 1]) * nb[2] + b[..., 2]]
    sigma = trilinear(density.unsqueeze(0), index, weight)[0] * valid
    alpha = 1 - torch.exp(-sigma * step)
    return t, alpha, index, weight, valid


def chunks(n: int, samples_per_ray: int, device: torch.device):
    """Slices of at most ``SAMPLES_PER_CHUNK`` rays × samples."""
    budget = SAMPLES_PER_CHUNK.get(device.type, SAMPLES_PER_CHUNK["cpu"])
    size = max(1, budget // max(samples_per_ray, 1))
    return [slice(i, min(i + size, n)) for i in range(0, n, size)]


def longest(lo, hi, origins, directions, near, far, step) -> int:
    """The most samples any ray marches (sizes the chunks)."""
    _, count = sample_range(lo, hi, origins, directions, near, far, step)
    return int(count.max()) if count.numel() else 0


def grid_march(density, lo, hi, origins, directions, near, far, step, gamma, occupancy):
    out = []
    for s in chunks(origins.shape[0], longest(lo, hi, origins, directions, near, far, step), origins.device):
        t, alpha, *_ = march_samples(density, lo, hi, origins[s], directions[s], near[s], far[s], step, occupancy)
        T = exclusive_transmittance(alpha.T).T  # T_0 .. T_{K-1}
        after = T * (1 - alpha)  # T_1 .. T_K
        w = T * alpha
        # A column K past the last sample: "no such sample" (depth inf, weight 0), and the T left at the end.
        none = t.new_full((t.shape[0], 1), math.inf)
        t = torch.cat([t, none], dim=1)
        w = torch.cat([w, torch.zeros_like(none)], dim=1)
        k = w.argmax(dim=1, keepdim=True)  # the first largest weight
        best = w.gather(1, k)
        k = torch.where(best > 0, k, w.shape[1] - 1)
        first = torch.cat([after < gamma, torch.ones_like(none, dtype=torch.bool)], dim=1).long().argmax(1, True)
        final = torch.cat([torch.ones_like(none), after], dim=1)[:, -1]
        out.append((final, w.sum(dim=1), t.gather(1, k)[:, 0], best[:, 0], t.gather(1, first)[:, 0]))
    return [torch.cat(parts) for parts in zip(*out, strict=True)] if out else [density.new_zeros(0)] * 5


def grid_composite(density, values, lo, hi, origins, directions, near, far, step, occupancy, depths):
    images, opacities = [], []
    c = values.shape[0]
    rows = c + 2 * bool(depths)
    samples = (1 + rows) * longest(lo, hi, origins, directions, near, far, step)
    for s in chunks(origins.shape[0], samples, origins.device):
        t, alpha, index, weight, valid = march_samples(
            density, lo, hi, origins[s], directions[s], near[s], far[s], step, occupancy
        )
        w = exclusive_transmittance(alpha.T).T * alpha  # (R, K)
        v = trilinear(values, index, weight) if density.numel() else values.new_zeros((c, *w.shape))
        if depths:  # two channels whose value is the sample's depth t and t²
            v = torch.cat([v, t[None], t.square()[None]])
        images.append((w * v).sum(dim=2))
        opacities.append(w.sum(dim=1))
    if not images:
        return values.new_zeros((rows, 0)), density.new_zeros(0)
    return torch.cat(images, dim=1), torch.cat(opacities)


def total_variation_grad(x, grad, scales, first, last):
    """``grad[first:last] += Σ_a scales[a] · (clamp(x_i − x_{i−1}) − clamp(x_{i+1} − x_i))`` over the axes of the
    contiguous (A, B, C, D) ``x`` with a non-zero scale (rows ``first:last`` of the first axis; the rows beside
    them are neighbours only): per axis one clamped difference, scattered to both its elements."""
    out = grad[first:last]
    for axis, scale in enumerate(scales):
        n = x.shape[axis]
        if n < 2 or not scale:
            continue
        diff = (x.narrow(axis, 1, n - 1) - x.narrow(axis, 0, n - 1)).clamp_(-1.0, 1.0).mul_(scale)
        step = torch.zeros_like(x)
        step.narrow(axis, 1, n - 1).add_(diff)
        step.narrow(axis, 0, n - 1).sub_(diff)
        out.add_(step[first:last])


def grid_samples(density, lo, hi, origins, directions, near, far, step, min_weight, occupancy):
    """Every (sample, tap) entry of weight ``T_k α_k · b > min_weight``: ray-major, front to back, the taps
    in :func:`taps`' order (that of ``torch.nonzero`` over rays × samples × taps)."""
    parts = []
    for s in chunks(origins.shape[0], 8 * longest(lo, hi, origins, directions, near, far, step), origins.device):
        t, alpha, index, weight, _ = march_samples(
            density, lo, hi, origins[s], directions[s], near[s], far[s], step, occupancy
        )
        w = (exclusive_transmittance(alpha.T).T * alpha)[..., None] * weight  # (R, K, 8)
        ray, k, tap = torch.nonzero(w > min_weight, as_tuple=True)
        parts.append((ray + s.start, index[ray, k, tap], w[ray, k, tap], t[ray, k]))
    if not parts:
        empty = origins.new_zeros(0)
        return empty.long(), empty.long(), empty, empty
    return tuple(torch.cat(p) for p in zip(*parts, strict=True))


def counted_entries(density: torch.Tensor, rays: int, run) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                                                   torch.Tensor]:
    """The fast backends' :func:`grid_samples` around their kernel: ``run(write, counts, offsets, ray, voxel,
    weight, depth)`` launches its counting pass (``write`` False: each of the ``rays`` rays' number of entries
    into ``counts``, the other outputs 1-element stand-ins, never written) or its writing pass (each ray's
    entries from ``offsets[n]`` on, the exclusive prefix sum of the counts); the outputs are allocated
    between the two."""
    counts = torch.empty(rays, dtype=torch.int32, device=density.device)  # the kernel writes every ray
    index, value = torch.zeros(1, dtype=torch.int64, device=density.device), density.new_zeros(1)  # stand-ins
    run(False, counts, index, index, index, value, value)
    ends = torch.cumsum(counts, 0)  # int64
    total = int(ends[-1])
    # Zeros, not empty: should the writing pass keep fewer entries of a ray than its count (a weight within rounding
    # of min_weight, the two passes compiled apart), the slots left are weight-0 entries of valid indices.
    ray = torch.zeros(total, dtype=torch.int64, device=density.device)
    voxel = torch.zeros_like(ray)
    weight = density.new_zeros(total)
    depth = density.new_zeros(total)
    if total:  # Taichi cannot take zero-size ndarrays
        run(True, counts, ends - counts, ray, voxel, weight, depth)
    return ray, voxel, weight, depth


__all__ = ["grid_composite", "grid_march", "grid_samples", "ray_box", "sample_range", "taps", "total_variation_grad",
           "trilinear"]
