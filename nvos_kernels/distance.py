"""Distances from every voxel to the nearest seed voxel: exact Euclidean on rectilinear grids
(:func:`distance_to_seeds`) and shortest paths over the 6-connected grid with given edge lengths
(:func:`geodesic_to_seeds`).

Convention:
    Voxel ``(k, j, i)`` of a plane-major ``(Z, Y, X)`` grid sits at the point
    ``(coords_z[k], coords_y[j], coords_x[i])``; each coordinate vector is strictly increasing
    (any units, any spacing: MPI planes are irregularly spaced in depth). Distances are in those
    units.
"""

from __future__ import annotations

import torch

from . import _validate as check
from ._backend import dispatch


def _coords(name: str, c: object, n: int, device: torch.device) -> torch.Tensor:
    c = check.tensor(name, c, ndim=1, layout=f"({n},)")
    if c.shape[0] != n:
        raise ValueError(
            f"{name} must have one coordinate per voxel along its axis ({n},), got {tuple(c.shape)}"
        )
    if c.device != device:
        raise ValueError(f"{name} must be on seeds' device {device}, got {c.device}")
    if not bool(torch.isfinite(c).all()):
        raise ValueError(f"{name} must be finite")
    if n > 1 and not bool((c[1:] > c[:-1]).all()):
        raise ValueError(f"{name} must be strictly increasing")
    return c.to(torch.float64)


def distance_to_seeds(
    seeds: torch.Tensor,
    coords_z: torch.Tensor,
    coords_y: torch.Tensor,
    coords_x: torch.Tensor,
    *,
    backend: str | None = None,
) -> torch.Tensor:
    """Euclidean distance from every voxel to the nearest seed voxel (exact).

    ``D[k, j, i] = min_{seeds[k', j', i']} sqrt((z_k - z_k')² + (y_j - y_j')² + (x_i - x_i')²)``

    with ``z = coords_z``, ``y = coords_y``, ``x = coords_x``; ``inf`` everywhere when there is no
    seed. Computed separably (the squared distance is a sum over axes): one exact 1D pass per axis,
    ``g(p) = min_q (c_p - c_q)² + f(q)``, by the Felzenszwalb–Huttenlocher lower envelope of
    parabolas, which holds for any sorted coordinates (parabola intersections are computed from the
    actual ``c_q``). Work is linear in the number of voxels; intermediate sums in float64 for the
    envelope, result float32.

    Args:
        seeds: (Z, Y, X) bool, True at seed voxels.
        coords_z: (Z,) strictly increasing coordinates of the planes.
        coords_y: (Y,) strictly increasing coordinates of the rows.
        coords_x: (X,) strictly increasing coordinates of the columns.
        backend: ``"taichi"`` (default) or ``"torch"`` (the twin: an O(L) loop per axis).

    Returns:
        (Z, Y, X) float32 distances, 0 at seeds, ``inf`` where no seed exists.

    Example:
        >>> s = torch.zeros(1, 1, 4, dtype=torch.bool); s[0, 0, 0] = True
        >>> one = torch.zeros(1)
        >>> d = distance_to_seeds(s, one, one, torch.tensor([0.0, 1.0, 3.0, 7.0]), backend="torch")
        >>> d.flatten().tolist()
        [0.0, 1.0, 3.0, 7.0]
    """
    seeds = _seeds(seeds)
    nz, ny, nx = seeds.shape
    cz = _coords("coords_z", coords_z, nz, seeds.device)
    cy = _coords("coords_y", coords_y, ny, seeds.device)
    cx = _coords("coords_x", coords_x, nx, seeds.device)
    if seeds.numel() == 0:
        return torch.zeros(seeds.shape, dtype=torch.float32, device=seeds.device)
    if not bool(seeds.any()):
        return torch.full(seeds.shape, float("inf"), dtype=torch.float32, device=seeds.device)
    return dispatch("distance", "distance_to_seeds", backend)(seeds, cz, cy, cx)


def _seeds(seeds: object) -> torch.Tensor:
    if not isinstance(seeds, torch.Tensor):
        raise TypeError(f"seeds must be a torch.Tensor (Z, Y, X), got {type(seeds).__name__}")
    if seeds.ndim != 3:
        raise ValueError(f"seeds must be (Z, Y, X), got shape {tuple(seeds.shape)}")
    if seeds.dtype != torch.bool:
        raise ValueError(f"seeds must have dtype bool, got {str(seeds.dtype).replace('torch.', '')}")
    return seeds.contiguous()


def geodesic_to_seeds(
    seeds: torch.Tensor,
    lengths: torch.Tensor,
    *,
    max_passes: int = 64,
    tolerance: float = 0.0,
    initial: torch.Tensor | None = None,
    backend: str | None = None,
) -> torch.Tensor:
    """Shortest-path distance from every voxel to the nearest seed voxel over the 6-connected grid.

    ``G[p] = min over 6-connected paths p → seed of the sum of the lengths of the edges crossed``,
    where ``lengths[a, k, j, i] ≥ 0`` is the length of the edge from voxel ``(k, j, i)`` to its +
    neighbour along axis ``a`` (0 = Z, 1 = Y, 2 = X; the last slice along ``a`` is unused; ``+inf``: no edge, so
    lengths of 0 and ``+inf`` make the field 0 exactly on what the seeds reach, :func:`reached_from_seeds`). The kernel
    backends compute it exactly from the voxels that can lower a neighbour — on the CPU a serial work
    list in distance order, on CUDA rounds of parallel relaxation (``nvos_kernels._sweeps``) — the
    tolerance and passes unused; for grids of 2³¹ voxels or more, and in the torch twin, by passes of
    sweeps (a path monotone along each axis is found in one pass; one that winds round obstacles needs
    more), repeated until no distance falls by more than ``tolerance`` in a pass: with ``tolerance=0``
    exact; after ``max_passes`` the result is an upper bound on the distance.

    Args:
        seeds: (Z, Y, X) bool, True at seed voxels.
        lengths: (3, Z, Y, X) float32 non-negative edge lengths (``+inf``: no edge).
        max_passes: most passes (≥ 1).
        tolerance: stop once a pass lowers no distance by more than this (≥ 0, in the lengths' units).
        initial: (Z, Y, X) float32 distances to start from: this function's result for a subset of ``seeds``
            (strokes only added since); the same result, to ``tolerance``. The kernel backends then visit only
            the voxels the new seeds lower.
        backend: ``"taichi"`` (default), ``"warp"`` or ``"torch"`` (the twin: axis sweeps, a whole-slice op
            per step; the same distances once converged).

    Returns:
        (Z, Y, X) float32 distances, 0 at seeds, ``inf`` where no seed exists.

    Example:
        >>> s = torch.zeros(1, 1, 4, dtype=torch.bool); s[0, 0, 0] = True
        >>> lengths = torch.zeros(3, 1, 1, 4); lengths[2, 0, 0] = torch.tensor([1.0, 0.5, 2.0, 0.0])
        >>> geodesic_to_seeds(s, lengths, backend="torch").flatten().tolist()
        [0.0, 1.0, 1.5, 3.5]
    """
    seeds = _seeds(seeds)
    lengths = check.tensor("lengths", lengths, ndim=4, layout="(3, Z, Y, X)", dtypes=(torch.float32,))
    if tuple(lengths.shape) != (3, *seeds.shape):
        raise ValueError(f"lengths must be (3, Z, Y, X) = {(3, *seeds.shape)} for seeds {tuple(seeds.shape)}, "
                         f"got {tuple(lengths.shape)}")
    check.same_device(seeds=seeds, lengths=lengths)
    if not isinstance(max_passes, int) or isinstance(max_passes, bool) or max_passes < 1:
        raise ValueError(f"max_passes must be an int >= 1, got {max_passes!r}")
    if not (isinstance(tolerance, (int, float)) and 0 <= tolerance < float("inf")):
        raise ValueError(f"tolerance must be a finite number >= 0, got {tolerance!r}")
    if seeds.numel() == 0:
        return torch.zeros(seeds.shape, dtype=torch.float32, device=seeds.device)
    if bool(torch.isnan(lengths).any()) or bool((lengths < 0).any()):
        raise ValueError("lengths must be non-negative (+inf: no edge), without NaN")
    if not bool(seeds.any()):
        return torch.full(seeds.shape, float("inf"), dtype=torch.float32, device=seeds.device)
    start = torch.where(seeds, 0.0, float("inf"))
    if initial is not None:
        initial = check.tensor("initial", initial, ndim=3, layout="(Z, Y, X)", dtypes=(torch.float32,))
        if initial.shape != seeds.shape or initial.device != seeds.device:
            raise ValueError(f"initial must match seeds {tuple(seeds.shape)} on {seeds.device}, got "
                             f"{tuple(initial.shape)} on {initial.device}")
        if bool(torch.isnan(initial).any()) or bool((initial < 0).any()):
            raise ValueError("initial must be non-negative distances (inf where unreached)")
        start = torch.minimum(start, initial)
    return dispatch("distance", "geodesic_to_seeds", backend)(start.contiguous(), lengths, max_passes,
                                                              float(tolerance))


def edges_within(mask: torch.Tensor) -> torch.Tensor:
    """(3, Z, Y, X) bool: the edges of :func:`geodesic_to_seeds`' layout (voxel to its + neighbour along each
    axis; the last slice along it False) whose two voxels are both in ``mask`` (Z, Y, X) bool."""
    mask = _seeds(mask)
    within = torch.zeros((3, *mask.shape), dtype=torch.bool, device=mask.device)
    for axis in range(3):
        n = mask.shape[axis]
        if n > 1:
            within[axis].narrow(axis, 0, n - 1).copy_(mask.narrow(axis, 0, n - 1) & mask.narrow(axis, 1, n - 1))
    return within


def reached_from_seeds(mask: torch.Tensor, seeds: torch.Tensor, *, backend: str | None = None) -> torch.Tensor:
    """The voxels of ``mask`` joined to a seed voxel of ``mask`` by 6-connected steps through ``mask``: the
    connected components of ``mask`` that hold a seed.

    :func:`geodesic_to_seeds` over edges of length 0 between two voxels of ``mask`` and none (``+inf``) elsewhere:
    the frontier (CUDA) and the work list (CPU) visit only what is reached, and the field stays on the device.

    Args:
        mask: (Z, Y, X) bool.
        seeds: (Z, Y, X) bool; seeds outside ``mask`` reach nothing.
        backend: :func:`geodesic_to_seeds`'s.

    Returns:
        (Z, Y, X) bool, within ``mask``.

    Example:
        >>> m = torch.tensor([[[True, True, False, True]]])
        >>> s = torch.tensor([[[True, False, False, False]]])
        >>> reached_from_seeds(m, s, backend="torch").flatten().tolist()
        [True, True, False, False]
    """
    mask, seeds = _seeds(mask), _seeds(seeds)
    if mask.shape != seeds.shape:
        raise ValueError(f"seeds {tuple(seeds.shape)} must have the shape of mask {tuple(mask.shape)}")
    check.same_device(mask=mask, seeds=seeds)
    lengths = torch.where(edges_within(mask), 0.0, float("inf"))
    # each pass of the torch twin's sweeps reaches at least one more voxel until none is left
    field = geodesic_to_seeds(seeds & mask, lengths, max_passes=max(1, mask.numel()), backend=backend)
    return field == 0


__all__ = ["distance_to_seeds", "edges_within", "geodesic_to_seeds", "reached_from_seeds"]
