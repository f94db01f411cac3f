"""The orders of the geodesic sweeps, shared by the Taichi and Warp backends.

A pass is either the eight octant raster scans (the CPU's serial order: a path monotone in one octant
is found in one pass) or six line sweeps (CUDA's: along each axis, each way, one thread per grid line);
passes repeat until one lowers no distance by more than the tolerance.

The third order, a work list (the CPU's when resuming from an earlier field: a correction's added strokes
lower the distances of a part of the grid, 30–70 % on a fitted MPI, where every pass scans all of it):
the voxels that can lower a neighbour are queued, and each voxel taken from the queue relaxes its six
neighbours, queuing those it lowered — exact, the tolerance unused. The queue is a ring of buckets of
distance (Dial's algorithm: the lowest bucket first, :data:`BUCKETS` of them, each as wide as the longest
edge over ``BUCKETS - 2``, so a relaxation never laps the ring), each a linked list of (voxel, distance)
entries; an entry whose voxel has since fallen lower is stale and skipped. Measured on fitted MPIs
(1.9M voxels): 0.4–0.7 voxels taken per grid voxel, 0.13–0.37 s, where the passes took 0.25–1.2 s
(a first-in-first-out list took 2–8 a voxel). From scratch the same voxels-per-pop cost makes it no
faster than the passes, so fresh fields keep them. Entries come from a pool of :data:`ENTRIES_PER_VOXEL`
per voxel; should it run out, raster passes finish from what the list reached (an upper bound
throughout).

The fourth, a frontier (CUDA's): rounds of one launch, each relaxing the six neighbours of every voxel on
its list in parallel (``atomic_min``) and listing those it lowered for the next round — Bellman–Ford from
the voxels that can lower a neighbour (the seeds' border from scratch, the new seeds' when resumed),
exact, the tolerance unused; the host looks at whether a list emptied once every :data:`FRONTIER_CHUNK`
rounds (a round reads its length on the device). A line sweep walks a grid line a thread, one voxel after
another, and a path that turns needs another pass of all six sweeps over the whole grid; the frontier
visits a voxel each time it falls (about twice from scratch) and needs as many rounds as the longest
shortest path has edges.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch

#: the eight octant orders of a raster pass: (+ or −) along Z, Y, X
OCTANTS = [(z, y, x) for z in (1, 0) for y in (1, 0) for x in (1, 0)]
#: the six line sweeps of a line pass: (axis, 1 = towards higher indices)
LINE_SWEEPS = [(axis, up) for axis in (0, 1, 2) for up in (1, 0)]
SWEEPS = ("raster", "lines", "worklist", "frontier")
#: the work list's ring of distance buckets (a power of two: a bucket's place in the ring is a bit mask)
BUCKETS = 4096
#: the work list's pool of queue entries, per grid voxel
ENTRIES_PER_VOXEL = 2
#: the frontier's rounds between two looks from the host at whether its list emptied (even: two lists alternate)
FRONTIER_CHUNK = 64


def sweep_order(device: torch.device, sweep: str | None, resumed: bool = False) -> str:
    """``sweep``, or by device when None: ``"frontier"`` on CUDA; elsewhere ``"worklist"`` when ``resumed``
    from an earlier field, else ``"raster"``."""
    if sweep is None:
        return "frontier" if device.type == "cuda" else ("worklist" if resumed else "raster")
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


def lowering_voxels(d: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """The flat int32 indices of the voxels of the field ``d`` (Z, Y, X) that can lower a neighbour."""
    active = torch.zeros(d.shape, dtype=torch.bool, device=d.device)
    for axis in range(3):
        n = d.shape[axis]
        if n < 2:
            continue
        lo, hi, length = d.narrow(axis, 0, n - 1), d.narrow(axis, 1, n - 1), lengths[axis].narrow(axis, 0, n - 1)
        active.narrow(axis, 0, n - 1).logical_or_(lo + length < hi)
        active.narrow(axis, 1, n - 1).logical_or_(hi + length < lo)
    return torch.nonzero(active.view(-1)).flatten().to(torch.int32)


def worklist_start(d: torch.Tensor, lengths: torch.Tensor) -> tuple[list[torch.Tensor], int, float, int]:
    """The work list's state over the field ``d`` (Z, Y, X): ``(arrays, count, width, first)`` —
    ``arrays`` = [the flat int32 indices of the voxels with a neighbour they can lower (``count`` of
    them), the entries' voxel (int32) and distance (float32) and their links (int32: the free entries
    chained from 0, -1 ends a list), the buckets' first entries (int32, -1: empty), and the state (int32:
    first free entry, live entries, 1 once the pool ran out)]; the buckets' ``width`` and the ``first``
    bucket to look in."""
    start = lowering_voxels(d, lengths)
    entries = ENTRIES_PER_VOXEL * d.numel() + 16
    links = torch.arange(1, entries + 1, dtype=torch.int32, device=d.device)
    links[-1] = -1
    width = max(float(lengths.max()) / (BUCKETS - 2), 1e-30) if lengths.numel() else 1.0
    first = int(float(d.view(-1)[start.long()].min()) / width) if len(start) else 0
    arrays = [start, torch.empty(entries, dtype=torch.int32, device=d.device),
              torch.empty(entries, dtype=torch.float32, device=d.device), links,
              torch.full((BUCKETS,), -1, dtype=torch.int32, device=d.device),
              torch.zeros(3, dtype=torch.int32, device=d.device)]
    return arrays, len(start), width, first


def frontier_start(d: torch.Tensor, lengths: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
    """The frontier's state over the field ``d`` (Z, Y, X): ``(lists, marks, counts)`` — two int32 lists of
    flat voxel indices (a round reads one and writes the other; the first holds the voxels that can lower a
    neighbour), each voxel's int32 mark (the last round it was listed for: a voxel is listed once a round)
    and the lists' int32 lengths, one a round of a chunk (``counts[0]`` the first list's)."""
    start = lowering_voxels(d, lengths)
    lists = [torch.empty(d.numel(), dtype=torch.int32, device=d.device) for _ in range(2)]
    lists[0][: len(start)] = start
    counts = torch.zeros(FRONTIER_CHUNK + 1, dtype=torch.int32, device=d.device)
    counts[0] = len(start)
    return lists, torch.zeros(d.numel(), dtype=torch.int32, device=d.device), counts


def frontier_rounds(round_: Callable[[int, int], None], counts: torch.Tensor) -> int:
    """Runs ``round_(slot, mark)`` until a round lists nothing: round ``slot`` of a chunk reads list ``slot % 2``
    of length ``counts[slot]`` and writes list ``(slot + 1) % 2``, its length ``counts[slot + 1]``; ``mark``
    counts the rounds from 1. Returns the rounds run."""
    mark = 0
    while True:
        for slot in range(FRONTIER_CHUNK):
            mark += 1
            round_(slot, mark)
        last = int(counts[FRONTIER_CHUNK])
        if last == 0:
            return mark
        counts.zero_()
        counts[0] = last
