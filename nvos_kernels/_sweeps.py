"""The pass structure of the geodesic sweeps, shared by the Taichi and Warp backends.

A pass is either the eight octant raster scans (the CPU's serial order: a path monotone in one octant
is found in one pass) or six line sweeps (CUDA's: along each axis, each way, one thread per grid line);
passes repeat until one lowers no distance by more than the tolerance.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch

#: the eight octant orders of a raster pass: (+ or −) along Z, Y, X
OCTANTS = [(z, y, x) for z in (1, 0) for y in (1, 0) for x in (1, 0)]
#: the six line sweeps of a line pass: (axis, 1 = towards higher indices)
LINE_SWEEPS = [(axis, up) for axis in (0, 1, 2) for up in (1, 0)]
SWEEPS = ("raster", "lines")


def sweep_order(device: torch.device, sweep: str | None) -> str:
    """``sweep``, or by device when None: ``"lines"`` on CUDA, ``"raster"`` elsewhere."""
    if sweep is None:
        return "lines" if device.type == "cuda" else "raster"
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
