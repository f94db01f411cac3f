"""Torch twin of the distance family: separable exact squared distance, one axis at a time.

``g(p) = min_q (c_p - c_q)² + f(q)`` along each axis in turn (x, then y, then z), written as a
running minimum over source positions ``q`` (O(L) whole-grid ops per axis): readable and exact,
meant for small grids; the Taichi kernel uses the linear-time lower envelope instead.
"""

from __future__ import annotations

import torch


def min_plus_parabola(f: torch.Tensor, c: torch.Tensor, dim: int) -> torch.Tensor:
    """``out[..p..] = min_q (c[p] - c[q])² + f[..q..]`` along ``dim`` (float64)."""
    shape = [1] * f.ndim
    shape[dim] = -1
    cp = c.view(shape)
    out = torch.full_like(f, float("inf"))
    for q in range(f.shape[dim]):
        out = torch.minimum(out, f.narrow(dim, q, 1) + (cp - c[q]) ** 2)
    return out


def distance_to_seeds(seeds, coords_z, coords_y, coords_x):
    f = torch.where(seeds, 0.0, float("inf")).to(torch.float64)
    for dim, c in ((2, coords_x), (1, coords_y), (0, coords_z)):
        f = min_plus_parabola(f, c, dim)
    return f.sqrt().to(torch.float32)


def _sweep(d: torch.Tensor, lengths: torch.Tensor, dim: int, forward: bool) -> None:
    """One in-place pass along ``dim``: ``d[i] = min(d[i], d[i ∓ 1] + length of the edge between)``."""
    n = d.shape[dim]
    steps = range(1, n) if forward else range(n - 2, -1, -1)
    for i in steps:
        prev = d.select(dim, i - 1 if forward else i + 1)
        edge = lengths.select(dim, i - 1 if forward else i)
        torch.minimum(d.select(dim, i), prev + edge, out=d.select(dim, i))


def geodesic_to_seeds(start, lengths, max_passes, tolerance):
    """Passes of six axis sweeps (± along X, Y, Z): simpler than the kernels' octant sweeps, and slower to
    converge (a staircase path needs a pass per turn); the same distances once converged, from scratch or
    from an earlier field."""
    d = start.to(torch.float32, copy=True)
    for _ in range(max_passes):
        before = d.clone()
        for dim in (2, 1, 0):
            for forward in (True, False):
                _sweep(d, lengths[dim], dim, forward)
        fell = before - d  # inf where a voxel was first reached, NaN (never > tolerance) where still unreached
        if not bool((fell > tolerance).any()):
            break
    return d


__all__ = ["distance_to_seeds", "geodesic_to_seeds", "min_plus_parabola"]
