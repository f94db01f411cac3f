"""The orders of the geodesic sweeps, shared by the Taichi and Warp backends.

A pass is either the eight octant raster scans (serial: a path monotone in one octant is found in one
pass; the CPU's for grids of 2³¹ voxels or more) or six line sweeps (along each axis, each way, one thread
per grid line; CUDA's for such grids); passes repeat until one lowers no distance by more than the
tolerance.

The third order, a work list (the CPU's; resumed from an earlier field, a correction's added strokes lower
the distances of a part of the grid, 30–70 % on a fitted MPI, where every pass scans all of it):
the voxels that can lower a neighbour are queued, and each voxel taken from the queue relaxes its six
neighbours, queuing those it lowered — exact, the tolerance unused. The queue is a ring of buckets of
distance (Dial's algorithm: the lowest bucket first, :data:`BUCKETS` of them, each as wide as the longest
edge over ``BUCKETS - 2``, so a relaxation never laps the ring), each a linked list of (voxel, distance)
entries; an entry whose voxel has since fallen lower is stale and skipped. Measured on fitted MPIs
(1.9M voxels): 0.4–0.7 voxels taken per grid voxel, 0.13–0.37 s, where the passes took 0.25–1.2 s
(a first-in-first-out list took 2–8 a voxel). From scratch, on the same fitted MPIs' fields: 0.35–0.50 s
where the passes (to a tolerance of 0.01) took 0.49–0.77 s; on the smooth random field of
``benchmarks/kernels.py`` the same time as the passes. Entries come from a pool of :data:`ENTRIES_PER_VOXEL`
per voxel; should it run out, raster passes finish from what the list reached (an upper bound
throughout).

The fourth, a frontier (CUDA's): rounds, each relaxing the six neighbours of every voxel on its list in
parallel (``atomic_min``) and listing those it lowered for the next round — Bellman–Ford from the voxels that
can lower a neighbour (the seeds' border from scratch, the new seeds' when resumed), exact, the tolerance
unused; the host looks at whether a list emptied once every :data:`FRONTIER_CHUNK` rounds (a round reads its
length on the device; Taichi runs several rounds a launch, each its own parallel loop, as a launch's Python
overhead, ~0.3 ms for a dozen arguments, exceeds a small round's work on a GPU; Warp one a launch). In near–far
order (:class:`Frontier`): a round relaxes only the voxels within a bound of distance and keeps the rest aside
until the bound passes them, so a voxel is lowered fewer times (a correction's field of a fitted MPI: 1.7–2.7
visits per lowered voxel where the plain frontier took 14.7; :data:`FRONTIER_SPAN`). A line sweep walks a grid
line a thread, one voxel after another, and a path that turns needs another pass of all six sweeps over the
whole grid.
"""

from __future__ import annotations

import math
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
#: the frontier's step of distance between two epochs, in mean edge lengths: fewer rounds (launches) for a wider
#: step, more visits per voxel. Counted on this CPU (visits per reached voxel, rounds): a fresh field of the fitted
#: statue MPI at ×0.5 (5M voxels, heavy-tailed lengths) 0.5: 2.7, 16,448; 1: 4.0, 10,048; 2: 6.0, 6,592; 5: 10.4,
#: 3,648; a correction's resumed field of fitted ``easy`` 1.5: 1.7; 5: 2.7; no bound: 14.7. On an H200 the rounds
#: set the time (paper-size field from scratch, ``benchmarks/geodesic_sweeps.py --spans 1,2,5``: 9.99 / 4.95 / 2.59 s;
#: ``benchmarks/RESULTS.md`` ``### geodesic_to_seeds``), so the widest step measured.
FRONTIER_SPAN = 5.0


def sweep_order(device: torch.device, sweep: str | None, voxels: int = 0) -> str:
    """``sweep``, or by device when None: ``"frontier"`` on CUDA, ``"worklist"`` elsewhere — the orders that
    index voxels by one int32, so only for grids of fewer than 2³¹ ``voxels`` (else the line sweeps on CUDA,
    the raster scans elsewhere)."""
    if sweep is None:
        flat = voxels < 2**31
        if device.type == "cuda":
            return "frontier" if flat else "lines"
        return "worklist" if flat else "raster"
    if sweep not in SWEEPS:
        raise ValueError(f"sweep must be one of {SWEEPS} or None, got {sweep!r}")
    if sweep in ("frontier", "worklist") and voxels >= 2**31:
        raise ValueError(f"sweep {sweep!r} indexes voxels by int32: at most 2^31 - 1 of them, got {voxels}")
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


def finite_lengths(lengths: torch.Tensor) -> tuple[float, float]:
    """The longest and the mean edge length, over the edges that exist (+inf: none; 0, 0 without any)."""
    if lengths.numel() == 0:
        return 0.0, 0.0
    longest = float(lengths.max())
    if longest < math.inf:  # the usual case: every edge exists (no mask to build over the grid)
        return longest, float(lengths.mean())
    finite = lengths[torch.isfinite(lengths)]
    return (float(finite.max()), float(finite.mean())) if finite.numel() else (0.0, 0.0)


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
    width = max(finite_lengths(lengths)[0] / (BUCKETS - 2), 1e-30)
    first = int(float(d.view(-1)[start.long()].min()) / width) if len(start) else 0
    arrays = [start, torch.empty(entries, dtype=torch.int32, device=d.device),
              torch.empty(entries, dtype=torch.float32, device=d.device), links,
              torch.full((BUCKETS,), -1, dtype=torch.int32, device=d.device),
              torch.zeros(3, dtype=torch.int32, device=d.device)]
    return arrays, len(start), width, first


class Frontier:
    """The frontier's state over a field ``d`` (Z, Y, X) and its host loop (module docstring), near–far: a round
    relaxes the listed voxels at or below the current ``bound`` and moves the others to the far list; once
    the near lists empty, the bound rises by :data:`FRONTIER_SPAN` mean edge lengths (at least a sixteenth of
    the longest edge), from at least the far list's lowest distance, and the far list is listed again.

    Arrays (the kernels' arguments, in this order after the flat field and lengths): ``lists`` — two int32
    lists of flat voxel indices (a round reads one and writes the other; the first starts with the voxels
    that can lower a neighbour); ``counts`` — their int32 lengths, one a round of a chunk (``counts[slot]``
    is read by round ``slot``, which writes ``counts[slot + 1]``); ``marks`` — each voxel's last round
    listed (a voxel is listed once a round); ``far``, ``far_count``, ``far_marks`` — the far list, its
    length and each voxel's last epoch in it.
    """

    def __init__(self, d: torch.Tensor, lengths: torch.Tensor):
        self.field = d.view(-1)  # the kernels lower it in place
        start = lowering_voxels(d, lengths)
        n, device = d.numel(), d.device
        self.lists = torch.empty((2, n), dtype=torch.int32, device=device)  # rows contiguous: a round's two lists
        self.lists[0, : len(start)] = start
        self.counts = torch.zeros(FRONTIER_CHUNK + 1, dtype=torch.int32, device=device)
        self.counts[0] = len(start)
        self.marks = torch.zeros(n, dtype=torch.int32, device=device)
        self.far = torch.empty(n, dtype=torch.int32, device=device)
        self.far_count = torch.zeros(1, dtype=torch.int32, device=device)
        self.far_marks = torch.zeros(n, dtype=torch.int32, device=device)
        # at least a sixteenth of the longest edge (a few long edges among zeros would make epochs without
        # end); no bound at all when every edge is 0
        longest, mean = finite_lengths(lengths)
        self.span = max(FRONTIER_SPAN * mean, longest / 16) or math.inf
        self.bound = self.lowest(start) + self.span
        self.epoch = 1
        self.rounds = 0

    @staticmethod
    def by_round(round_: Callable[[int, int, int, float], None]) -> Callable[[int, int, float], None]:
        """A chunk for :meth:`run` of :data:`FRONTIER_CHUNK` calls ``round_(slot, mark, epoch, bound)``."""
        def chunk(mark: int, epoch: int, bound: float) -> None:
            for slot in range(FRONTIER_CHUNK):
                round_(slot, mark + slot, epoch, bound)

        return chunk

    def lowest(self, voxels: torch.Tensor) -> float:
        """The lowest distance of the field at flat ``voxels`` (0 for none)."""
        return float(self.field[voxels.long()].min()) if len(voxels) else 0.0

    def arrays(self, slot: int) -> list[torch.Tensor]:
        """The arrays of round ``slot`` of a chunk: read list, written list, counts, marks, far list, its count
        and marks."""
        return [self.lists[slot % 2], self.lists[(slot + 1) % 2], self.counts, self.marks, self.far,
                self.far_count, self.far_marks]

    def chunk_arrays(self) -> list[torch.Tensor]:
        """The arrays of a whole chunk (a kernel that runs its rounds itself): the two lists as one (2, N) array
        (round ``slot`` reads row ``slot % 2``), then those of :meth:`arrays` after the lists."""
        return [self.lists, *self.arrays(0)[2:]]

    def run(self, chunk: Callable[[int, int, float], None]) -> None:
        """Runs ``chunk(mark, epoch, bound)`` — :data:`FRONTIER_CHUNK` rounds, round ``slot`` of them with the mark
        ``mark + slot`` (:meth:`arrays`) — until no list, near or far, holds a voxel; marks count the rounds
        from 1. :meth:`by_round` makes a chunk of one launch a round."""
        counts = self.counts
        while True:
            chunk(self.rounds + 1, self.epoch, self.bound)
            self.rounds += FRONTIER_CHUNK
            last = int(counts[FRONTIER_CHUNK])
            if last == 0:
                last = int(self.far_count[0])
                if last == 0:
                    return
                self.lists[0, :last] = self.far[:last]
                self.far_count.zero_()
                self.epoch += 1
                self.bound = max(self.bound, self.lowest(self.lists[0, :last])) + self.span
            counts.zero_()
            counts[0] = last
