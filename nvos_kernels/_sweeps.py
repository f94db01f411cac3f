"""The orders of the geodesic sweeps, shared by the Taichi and Warp backends.

A pass is either the eight octant raster scans (the CPU's serial order: a path monotone in one octant
is found in one pass) or six line sweeps (CUDA's: along each axis, each way, one thread per grid line);
passes repeat until one lowers no distance by more than the tolerance.

The third order, a work list (the CPU's when resuming from an earlier field: a correction's added strokes
lower the distances of a part of the grid, ~30 % on a fitted MPI, where every pass scans all of it):
the voxels that can lower a neighbour are queued, and each voxel popped relaxes its six neighbours, queuing
those it lowered (first in, first out; exact, the tolerance unused). Popped in breadth-first order from a
few seeds, voxels are lowered many times over (measured: ~30 pops a voxel on a fitted MPI from scratch,
where four raster passes scan each voxel 32 times at a fraction of a pop's cost); so the list is for
resuming, and after :data:`WORKLIST_POPS` pops a voxel the passes finish from what it reached (an upper
bound throughout).
"""

from __future__ import annotations

from collections.abc import Iterator

import torch

#: the eight octant orders of a raster pass: (+ or −) along Z, Y, X
OCTANTS = [(z, y, x) for z in (1, 0) for y in (1, 0) for x in (1, 0)]
#: the six line sweeps of a line pass: (axis, 1 = towards higher indices)
LINE_SWEEPS = [(axis, up) for axis in (0, 1, 2) for up in (1, 0)]
SWEEPS = ("raster", "lines", "worklist")
#: a work list stops after this many pops per grid voxel; raster passes finish the field
WORKLIST_POPS = 4


def sweep_order(device: torch.device, sweep: str | None, resumed: bool = False) -> str:
    """``sweep``, or by device when None: ``"lines"`` on CUDA; elsewhere ``"worklist"`` when ``resumed`` from
    an earlier field, else ``"raster"``."""
    if sweep is None:
        return "lines" if device.type == "cuda" else ("worklist" if resumed else "raster")
    if sweep not in SWEEPS:
        raise ValueError(f"sweep must be one of {SWEEPS} or None, got {sweep!r}")
    return sweep


def passes(max_passes: int, changed: torch.Tensor) -> Iterator[int]:
    """Yields pass numbers while the previous pass changed something (``changed[0]`` set by the kernels;
    reset here before each pass), at most ``max_passes``."""
    for n in range(max_passes):
        changed.zero_()
        yield n
        if int(changed.item()) == 0:
            return


def worklist_start(d: torch.Tensor, lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, int]:
    """``(queue, queued, count)`` of a work list over the field ``d`` (Z, Y, X): the voxels with a neighbour
    they can lower (``d[p] + length < d[q]``) in a ring buffer of ``numel + 1`` int32 flat indices (its first
    ``count``), and (Z, Y, X) uint8 ``queued`` flags (1 for those)."""
    active = torch.zeros(d.shape, dtype=torch.bool, device=d.device)
    for axis in range(3):
        n = d.shape[axis]
        if n < 2:
            continue
        lo, hi, length = d.narrow(axis, 0, n - 1), d.narrow(axis, 1, n - 1), lengths[axis].narrow(axis, 0, n - 1)
        active.narrow(axis, 0, n - 1).logical_or_(lo + length < hi)
        active.narrow(axis, 1, n - 1).logical_or_(hi + length < lo)
    index = torch.nonzero(active.view(-1)).flatten().to(torch.int32)
    queue = torch.empty(d.numel() + 1, dtype=torch.int32, device=d.device)
    queue[: len(index)] = index
    return queue, active.to(torch.uint8).contiguous(), len(index)
