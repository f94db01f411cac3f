"""Exact s-t minimum cut on 3D 6-connected grid graphs with float32 capacities.

The graph is the one PyMaxflow's grid helpers build, so the two solvers take the same inputs and
their results can be compared directly (see :func:`maxflow_grid` and :func:`pymaxflow_grid`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from . import _validate as check
from ._backend import dispatch


@dataclass
class MaxflowResult:
    """Result of :func:`maxflow_grid`.

    Attributes:
        flow: value of the maximum flow = capacity of the minimum cut, summed in float64 from the
            input capacities over the cut that ``sink_side`` describes.
        sink_side: (Z, Y, X) bool, True where the voxel can still reach the sink in the residual
            graph of the maximum flow (PyMaxflow's ``get_grid_segments`` convention: True = SINK
            side). This is the largest sink side among all minimum cuts, hence unique.
        push_rounds: parallel push/relabel rounds run (the CPU's FIFO solver: passes over its queue).
        global_relabels: exact global relabels (BFS from the sink) run, the last one proving
            optimality and giving ``sink_side``.
        converged: True; the solver only returns once no excess can reach the sink.
        stats: backend-specific counters (e.g. BFS sweeps).
    """

    flow: float
    sink_side: torch.Tensor
    push_rounds: int
    global_relabels: int
    converged: bool = True
    stats: dict = field(default_factory=dict)


def _validate(source, sink, edges):
    source = check.tensor("source", source, ndim=3, layout="(Z, Y, X)", dtypes=(torch.float32,))
    sink = check.tensor("sink", sink, ndim=3, layout="(Z, Y, X)", dtypes=(torch.float32,))
    edges = check.tensor("edges", edges, ndim=4, layout="(3, Z, Y, X)", dtypes=(torch.float32,))
    if sink.shape != source.shape:
        raise ValueError(f"sink must have source's shape {tuple(source.shape)}, got {tuple(sink.shape)}")
    if tuple(edges.shape) != (3, *source.shape):
        raise ValueError(f"edges must be (3, Z, Y, X) = {(3, *source.shape)}, got {tuple(edges.shape)}")
    check.same_device(source=source, sink=sink, edges=edges)
    nz, ny, nx = source.shape
    used = {  # the last slice along each axis has no +neighbour and is ignored
        "edges[0]": edges[0, : max(nz - 1, 0)],
        "edges[1]": edges[1, :, : max(ny - 1, 0)],
        "edges[2]": edges[2, :, :, : max(nx - 1, 0)],
    }
    for name, x in {"source": source, "sink": sink, **used}.items():
        if x.numel() == 0:
            continue
        if not bool(torch.isfinite(x).all()):
            raise ValueError(
                f"{name} must hold finite capacities, got {int((~torch.isfinite(x)).sum())} non-finite"
            )
        if bool((x < 0).any()):
            raise ValueError(f"{name} must hold non-negative capacities, got minimum {float(x.min())}")
    return source, sink, edges


def grid_cut_energy(
    source: torch.Tensor, sink: torch.Tensor, edges: torch.Tensor, sink_side: torch.Tensor
) -> float:
    """Capacity of the s-t cut given by a labelling of the grid graph, summed in float64.

    ``E(L) = Σ_{p: L_p} source_p + Σ_{p: ¬L_p} sink_p + Σ_{axis} Σ_{p: L_p ≠ L_{p+e_axis}} edges[axis, p]``

    where ``L = sink_side``. For a minimum cut this equals the maximum flow; it is also the energy
    of a binary MRF whose unaries are the terminal capacities and whose pairwise Potts weights are
    ``edges``. Computed in chunks of planes, so the float64 temporaries stay small.

    Args:
        source, sink: (Z, Y, X) float terminal capacities.
        edges: (3, Z, Y, X) float neighbour capacities (+z, +y, +x).
        sink_side: (Z, Y, X) bool labelling, True = sink side.

    Returns:
        The cut capacity as a Python float.
    """
    nz = source.shape[0]
    step = max(1, (1 << 23) // max(1, source[0].numel()))
    total = torch.zeros((), dtype=torch.float64, device=source.device)
    L = sink_side.bool()
    for z0 in range(0, nz, step):
        z1 = min(nz, z0 + step)
        lab = L[z0:z1]
        total += torch.where(lab, source[z0:z1], sink[z0:z1]).double().sum()
        zz = min(z1, nz - 1)  # +z edges leave planes z0 .. zz - 1
        if zz > z0:
            cut = L[z0:zz] != L[z0 + 1 : zz + 1]
            total += torch.where(cut, edges[0, z0:zz], 0).double().sum()
        cut = lab[:, :-1] != lab[:, 1:]
        total += torch.where(cut, edges[1, z0:z1, :-1], 0).double().sum()
        cut = lab[:, :, :-1] != lab[:, :, 1:]
        total += torch.where(cut, edges[2, z0:z1, :, :-1], 0).double().sum()
    return float(total)


def maxflow_grid(
    source: torch.Tensor, sink: torch.Tensor, edges: torch.Tensor, *, backend: str | None = None
) -> MaxflowResult:
    """Exact minimum s-t cut of a 3D 6-connected grid graph, by parallel push-relabel.

    The graph has one node per voxel ``p = (k, j, i)`` of a ``(Z, Y, X)`` grid and

    * terminal edges ``s -> p`` of capacity ``source[p]`` and ``p -> t`` of capacity ``sink[p]``;
    * for each axis ``a`` (0 = z, 1 = y, 2 = x), a pair of directed edges ``p <-> p + e_a`` both of
      capacity ``edges[a, p]`` (symmetric). ``edges[a]`` at the last index along axis ``a`` has no
      neighbour and is ignored (neither validated nor used).

    It returns the maximum flow value and the sink side of a minimum cut, i.e. it minimises the
    binary energy ``E(L) = Σ_p [L_p] source_p + [¬L_p] sink_p + Σ_{a,p} [L_p ≠ L_{p+e_a}] edges[a,p]``
    (``L = sink_side``; see :func:`grid_cut_energy`).

    PyMaxflow equivalence (``get_grid_segments`` is True on the SINK side)::

        g = maxflow.Graph[float]()
        ids = g.add_grid_nodes((Z, Y, X))
        for a in range(3):
            structure = np.zeros((3, 3, 3)); structure[tuple(1 + (a == b) for b in range(3))] = 1
            g.add_grid_edges(ids, weights=edges[a], structure=structure, symmetric=True)
        g.add_grid_tedges(ids, source, sink)
        flow = g.maxflow(); sink_side = g.get_grid_segments(ids)

    (:func:`pymaxflow_grid` does exactly this.) ``sink_side`` is the set of voxels that can still
    reach the sink in the residual graph of a maximum flow; that set is the same for every maximum
    flow, so it agrees with PyMaxflow's labelling up to float32 rounding of residuals (near-ties).

    Algorithm (Taichi, CPU and CUDA): flow straight through each voxel (``min(source, sink)``) is
    sent first; then rounds of parallel pushes to admissible neighbours (atomic excess updates,
    no races: see ``nvos_kernels._taichi.maxflow``) and parallel relabels, with an exact global
    relabel (BFS from the sink over residual edges, by alternating line sweeps run to their
    fixpoint) every few rounds; on the CPU one thread runs the same pushes and relabels in
    first-in first-out order over the voxels that hold excess, with a breadth-first global relabel
    (``nvos_kernels._taichi.maxflow.CPU_ALGORITHM``). Nodes that cannot reach the sink get height ∞ (this subsumes the
    gap heuristic). It stops when no node with excess can reach the sink, which proves the
    preflow maximum; it never stops after a fixed number of rounds. ``flow`` is then the capacity
    of the resulting cut summed in float64 from the inputs, exact up to float32 rounding of the
    solver's residuals.

    Memory: 36 bytes per voxel of solver state (6 float32 residuals, float32 excess, float32 sink
    residual, int32 height) on the inputs' device, plus the caller's 20 bytes per voxel of inputs
    and 2 bytes per voxel for the result: about 58 bytes per voxel, 18 GB at 1408×1156×192
    (312M voxels).

    Args:
        source: (Z, Y, X) float32 capacities from the source, ≥ 0 and finite.
        sink: (Z, Y, X) float32 capacities to the sink, ≥ 0 and finite.
        edges: (3, Z, Y, X) float32 symmetric capacities between each voxel and its +z, +y, +x
            neighbour, ≥ 0 and finite where used.
        backend: ``"taichi"`` (default) or ``"torch"`` (the readable twin; small grids only).

    Returns:
        :class:`MaxflowResult` with ``flow``, ``sink_side`` (Z, Y, X) bool and iteration counts.

    Example:
        >>> s = torch.tensor([[[3.0, 0.0]]]); t = torch.tensor([[[0.0, 2.0]]])
        >>> e = torch.zeros(3, 1, 1, 2); e[2, 0, 0, 0] = 1.0
        >>> r = maxflow_grid(s, t, e, backend="torch")
        >>> r.flow, r.sink_side.flatten().tolist()
        (1.0, [False, True])
    """
    source, sink, edges = _validate(source, sink, edges)
    if source.numel() == 0:
        return MaxflowResult(0.0, torch.zeros(source.shape, dtype=torch.bool, device=source.device), 0, 0)
    sink_side, stats = dispatch("maxflow", "maxflow_grid", backend)(source, sink, edges)
    flow = grid_cut_energy(source, sink, edges, sink_side)
    return MaxflowResult(
        flow=flow,
        sink_side=sink_side,
        push_rounds=int(stats.pop("push_rounds")),
        global_relabels=int(stats.pop("global_relabels")),
        stats=stats,
    )


def pymaxflow_grid(source: torch.Tensor, sink: torch.Tensor, edges: torch.Tensor) -> MaxflowResult:
    """The same cut by PyMaxflow's Boykov–Kolmogorov solver (optional dev dependency).

    Builds the graph exactly as :func:`maxflow_grid` documents. For tests and benchmarks; needs
    ``pip install PyMaxflow`` (imported here, lazily). Iteration counts are 0 (BK has none).
    """
    import maxflow  # noqa: PLC0415 - optional dependency
    import numpy as np

    source, sink, edges = _validate(source, sink, edges)
    s, t, e = (x.detach().cpu().numpy() for x in (source, sink, edges))
    g = maxflow.Graph[float]()
    ids = g.add_grid_nodes(s.shape)
    for a in range(3):
        structure = np.zeros((3, 3, 3))
        structure[tuple(1 + int(a == b) for b in range(3))] = 1
        g.add_grid_edges(ids, weights=e[a], structure=structure, symmetric=True)
    g.add_grid_tedges(ids, s, t)
    flow = g.maxflow()
    seg = torch.from_numpy(np.ascontiguousarray(g.get_grid_segments(ids))).to(source.device)
    return MaxflowResult(float(flow), seg, 0, 0)


__all__ = ["MaxflowResult", "grid_cut_energy", "maxflow_grid", "pymaxflow_grid"]
