"""Post-processing: a binary MRF on the voxel grid, minimised exactly by a graph cut.

``E(y) = Σ_p φ_p(y_p) + α Σ_{(p,q) 6-neighbours} ψ_pq [y_p ≠ y_q]``, ``φ = w1 φ^c + w2 φ^d``:

- ``φ^c``: the classifier: ``φ^c_p(fg) = 1 − P_p``, ``φ^c_p(bg) = P_p``.
- ``φ^d``: the scribbles as soft seeds that fade with the metric distance to them:
  ``φ^d_p(bg) = exp(−d_fg(p) / λ)``, ``φ^d_p(fg) = exp(−d_bg(p) / λ)``, with ``d_fg`` / ``d_bg``
  the exact Euclidean distance to the nearest lifted fg / bg scribble voxel
  (``nvos_kernels.distance_to_seeds``) and ``λ`` = ``falloff`` × the grid's width (its last axis, in
  voxels; 4 % in the paper's energy, measured on the synthetic presets: 0.952 / 0.547 test IoU on easy /
  camouflage against 0.935 / 0.539 with a 3-voxel λ and 0.934 / 0.540 without post-processing; default
  6 % with the colour-stopped pull below, which keeps the longer reach off what the stroke stands on:
  over three stroke draws × three styles real captures +0.011, fitted presets +0.003, ``benchmarks/RESULTS.md``
  ``### a scribble pull that stops at colour edges``). A voxel on
  a scribble pays ``w2`` to take the other label; far from every scribble the classifier decides.
  With ``β`` = ``contrast_falloff`` > 0 the seeds also fade with what lies between:
  ``φ^d_p(bg) = exp(−d_fg(p) / λ − c_fg(p) / β)``, ``c_fg`` the least total change ``Σ ‖v_p − v_q‖``
  of ``v = [α, RGB]`` along any 6-connected path from p to a fg scribble voxel
  (``nvos_kernels.geodesic_to_seeds``): a stroke pulls the rest of its object, not the differently
  coloured thing it stands on (``β`` = 0: the paper's term; default 1: over three stroke draws × three
  styles, real captures +0.030 IoU, fitted presets −0.002, exact +0.001; ``benchmarks/RESULTS.md``
  ``### a scribble pull that stops at colour edges``). The paths cross only voxels of α ≥ ``pull_min_alpha``
  (default 1e-3, the selection's emptiness threshold): empty voxels are background whatever their pull, and a
  field over the occupied voxels alone costs a fifth of one over the whole grid at the paper's size on a GPU.
- the depth prior (``depth_prior`` ``w_z``, default by volume: 1 in an MPI, 0 in a grid): ``φ_p(fg) +=
  w_z · min(1, max(0, z_p / z_hi − 1, z_lo / z_p − 1) / r)``, ``z_p`` the voxel's depth in the volume's reference
  camera, ``z_lo`` / ``z_hi`` the 5th / 95th percentiles of the foreground stroke voxels' depths, ``r`` =
  ``depth_range`` (1: full at twice the strokes' farthest depth or half their nearest). What lies far in front of
  or behind everything the foreground strokes touch is foreground only where the strokes' pull or the pairwise
  term carries it there (at full ramp the classifier alone cannot: its unary differs by at most ``w1``); a stroke
  on it widens the range. It keeps a classifier trained on a few strokes from extrapolating onto the backdrop
  (``benchmarks/RESULTS.md`` ``### a depth prior``).
- ``ψ_pq = Dist(p, q)⁻¹ · exp(−‖v_p − v_q‖² / σ)``, ``v = [α, RGB]`` (``v_IBR``), ``Dist`` the
  metric distance between the voxel centres in units of the lateral voxel size at the middle
  plane (so an in-plane neighbour at mid depth has ``Dist = 1``).

Metric voxel coordinates: plane ``d`` sits at depth ``z_d``; its pixels are ``z_d / f`` apart.
The distance transform needs a rectilinear grid, so it places rows and columns at the middle
plane's pixel size and planes at their depths (exact for that grid); the pairwise term uses
the exact per-plane spacing.

Defaults are the paper's (``w1 = 1, w2 = 10, α = 0.1, σ = 1``). The graph cut runs at full
resolution by default; ``downsample=4, planes=20`` is the paper's reduced mode (4× in x, y and
the 20-plane window holding most of the foreground probability; outside it: background).

The **3D graph-cut baseline** uses the same energy with the classifier unary replaced by the
nearest-scribble feature distance: ``φ_p(fg) = e_fg / (e_fg + e_bg)``, where ``e_fg`` is the
distance in ``v_IBR`` from voxel p to the nearest foreground scribble voxel.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

import nvos_kernels as nk

from .config import add_options, from_args, option
from .selection import Lifted, Selection
from .timing import synchronize
from .volumes import Volume, flat_indices

#: the paper's energy as changes to :class:`PostprocessConfig`: the pull fades with distance only, λ 4 % of the width
PAPER_ENERGY = {"contrast_falloff": 0.0, "falloff": 0.04, "depth_prior": 0.0}


@dataclass
class PostprocessConfig:
    """Weights of the post-processing energy (paper defaults)."""

    w1: float = option(1.0, "weight of the classifier unary")
    w2: float = option(10.0, "weight of the scribble-distance unary")
    smoothness: float = option(0.1, "alpha: weight of the pairwise term")
    sigma: float = option(1.0, "sigma of the pairwise feature contrast")
    falloff: float = option(0.06, "lambda: scribble-distance falloff, as a fraction of the grid's width (the "
                                  "paper's energy: 0.04)")
    far: float = option(0.0, "far-field prior: cost of foreground at distance far_range or more from every "
                             "foreground scribble voxel (rising linearly from 0 on them); 0: off")
    far_range: float = option(0.25, "far-field prior: its range, as a fraction of the grid's width")
    depth_prior: float = option(-1.0, "depth prior: cost of foreground at depths (in the volume's reference camera) "
                                      "depth_range or more outside the foreground strokes' (relative: 1 = twice as "
                                      "far, or half as near); 0: off; -1: by volume (MPI 1, grid 0)")
    depth_range: float = option(1.0, "depth prior: its range, relative to the foreground strokes' depths")
    contrast_falloff: float = option(1.0, "beta: the scribble pull also fades by e for every beta of total "
                                          "change in [alpha, RGB] on the way to the scribble; 0: off (the paper's)")
    pull_min_alpha: float = option(1e-3, "the colour-stopped pull's paths cross only voxels of alpha at least this "
                                         "(empty space between objects carries no pull, and the field visits "
                                         "only the occupied voxels: 5x faster at the paper's size on a GPU; the "
                                         "default is the selection's own emptiness threshold, "
                                         "SelectConfig.min_alpha); 0: every voxel")
    downsample: int = option(1, "solve on a grid down-sampled this much in x and y (paper: 4)")
    planes: int = option(0, "solve only on this many planes around the object, 0 = all (paper: 20)")

    @classmethod
    def paper(cls, **changes) -> PostprocessConfig:
        """The paper's energy (:data:`PAPER_ENERGY`: the 3D graph-cut baseline, the ``ours_paper`` ablation)."""
        return cls(**{**PAPER_ENERGY, **changes})

    def __post_init__(self) -> None:
        for name in ("w1", "w2", "smoothness", "contrast_falloff", "far", "planes", "pull_min_alpha"):
            if not getattr(self, name) >= 0:  # also NaN
                raise ValueError(f"PostprocessConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not (self.depth_prior >= 0 or self.depth_prior == -1):
            raise ValueError(f"PostprocessConfig.depth_prior must be >= 0 or -1 (by volume), got {self.depth_prior!r}")
        for name in ("sigma", "falloff", "far_range", "depth_range", "downsample"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PostprocessConfig.{name} must be > 0, got {getattr(self, name)!r}")


#: the capacity of a hard constraint in a caller's unaries (a stroke pixel's other label): far above any sum of
#: unary and pairwise costs the 2D cuts here meet
HARD = 1e6


#: the prefix of the energy's CLI flags (``--energy-depth-prior``): some of its field names (``planes``, ``sigma``,
#: ``smoothness``) are other settings' too
FLAG_PREFIX = "energy_"


def add_energy_options(parser) -> None:
    """The :class:`PostprocessConfig` fields as ``--energy-*`` flags of ``parser``, in a group of their own."""
    add_options(parser.add_argument_group("graph-cut energy (ours)"), PostprocessConfig, prefix=FLAG_PREFIX)


def energy_from_args(args) -> PostprocessConfig:
    """The :class:`PostprocessConfig` of parsed ``--energy-*`` flags (:func:`add_energy_options`)."""
    return from_args(PostprocessConfig, args, FLAG_PREFIX)


def ibr_features(volume: Volume) -> torch.Tensor:
    """(4, *shape) ``[α, R, G, B]``: the voxel values the pairwise term compares."""
    return torch.cat([volume.alpha.unsqueeze(0), volume.color[:3]], dim=0)


def pairwise_edges(volume: Volume, features: torch.Tensor, smoothness: float, sigma: float) -> torch.Tensor:
    """(3, *shape) capacities ``α Dist⁻¹ exp(−‖v_p − v_q‖² / σ)`` to the + neighbour along each grid axis, ``Dist``
    the volume's :meth:`~nvos.volumes.Volume.edge_lengths`."""
    edges = torch.zeros((3, *volume.shape), dtype=torch.float32, device=volume.device)
    for (axis, squared), dist in zip(_neighbour_differences(features), volume.edge_lengths(), strict=True):
        edges[axis].narrow(axis, 0, squared.shape[axis]).copy_(smoothness * torch.exp(-squared / sigma) / dist)
    return edges


def _neighbour_differences(features: torch.Tensor):
    """``(axis, ‖v_p − v_q‖²)`` per grid axis, between each voxel and its + neighbour (one shorter along it)."""
    for axis in range(3):
        n = features.shape[axis + 1]
        yield axis, ((features.narrow(axis + 1, 1, n - 1) - features.narrow(axis + 1, 0, n - 1)) ** 2).sum(0)


def seed_mask(volume: Volume, seeds_index: torch.Tensor) -> torch.Tensor:
    """(*shape) bool, True at the seed voxels ``seeds_index`` (N, 3)."""
    seeds = torch.zeros(volume.shape, dtype=torch.bool, device=volume.device)
    seeds[tuple(seeds_index.T)] = True
    return seeds


def seed_distance(volume: Volume, seeds: torch.Tensor, *, backend: str | None = None) -> torch.Tensor:
    """(*shape) metric distance (in the units of :meth:`~nvos.volumes.Volume.axis_coordinates`) of every voxel to
    the nearest seed voxel (``seeds``: :func:`seed_mask`)."""
    return nk.distance_to_seeds(seeds, *volume.axis_coordinates(), backend=backend)


def contrast_lengths(volume: Volume, features: torch.Tensor) -> torch.Tensor:
    """(3, *shape) ``‖v_p − v_q‖`` from each voxel to its + neighbour along each grid axis (0 on the last slice)."""
    lengths = torch.zeros((3, *volume.shape), dtype=torch.float32, device=volume.device)
    for axis, squared in _neighbour_differences(features):
        lengths[axis].narrow(axis, 0, squared.shape[axis]).copy_(squared.sqrt())
    return lengths


def incident_weight(edges: torch.Tensor) -> torch.Tensor:
    """(D, H, W) sum of the pairwise capacities of each voxel's (up to 6) edges."""
    d, h, w = edges.shape[1:]
    out = torch.zeros_like(edges[0])
    for axis, n in enumerate((d, h, w)):
        if n < 2:
            continue
        forward = edges[axis].narrow(axis, 0, n - 1)  # edge p -> p + e_axis, stored at p
        out.narrow(axis, 0, n - 1).add_(forward)
        out.narrow(axis, 1, n - 1).add_(forward)
    return out


def hard_gap(diff: torch.Tensor, wsum: torch.Tensor) -> float:
    """A unary gap that decides a voxel whatever its own unary: added to the cost of one label it
    makes ``|cost_fg − cost_bg|`` exceed every voxel's incident pairwise weight ``wsum``, so the
    dominance argument of :func:`solve` forces the other label (``diff = cost_fg − cost_bg``)."""
    return float(diff.abs().max()) + 2 * float(wsum.max()) + 1


#: The cut runs on the bounding box of the undecided voxels unless that box holds more than this many voxels
#: per undecided one; then each 6-connected group of undecided voxels is cut in its own box, the boxes packed
#: side by side into a few grids (a fitted volume's fog leaves thousands of small groups spread over the
#: whole grid: measured on the fitted ``camouflage`` preset, 10,110 undecided voxels in 1,782 groups, the
#: largest 602, and a bounding box of all 1.87M voxels).
PACK_RATIO = 8


def solve(cost_fg: torch.Tensor, cost_bg: torch.Tensor, edges: torch.Tensor, fixed_bg: torch.Tensor | None = None,
          *, backend: str | None = None):
    """Exact minimiser of ``Σ cost(y_p) + Σ edges [y_p ≠ y_q]`` (optionally with ``fixed_bg`` voxels forced
    to background): ``(labels, result, stats)``. Foreground = source side.

    Exact reduction first: a voxel whose unary prefers one label by more than the sum of its
    incident pairwise weights takes that label in every minimiser (flipping it to the other label
    costs more than any pairwise term can save). Those voxels, and ``fixed_bg``, are decided; each
    pairwise term between an undecided voxel and a decided one is folded into the undecided
    voxel's unary, and the cut runs on the undecided voxels alone (:func:`_folded` works on their list,
    not on the grid), moved into the bounding box of the undecided voxels. The result is the exact
    minimiser of the whole energy, usually from a much smaller graph. When the undecided voxels are
    scattered (:data:`PACK_RATIO`), each 6-connected group of them is a problem of its own (no edge joins
    two groups once the decided voxels are folded in): a single voxel takes its cheaper folded label,
    larger groups are cut in their own boxes, laid out on shelves in one grid per class of depth
    (:func:`_shelves`: a few grids, each cut by one solve) with no edges between them. A grid's cells that
    hold no undecided voxel are padding: background, without edges.
    """
    diff = cost_fg - cost_bg
    wsum = incident_weight(edges)
    decided_fg = -diff > wsum
    undecided = diff <= wsum
    undecided &= ~decided_fg
    if fixed_bg is not None:
        decided_fg &= ~fixed_bg
        undecided &= ~fixed_bg
    labels = decided_fg.clone()
    voxels = torch.nonzero(undecided)  # (N, 3)
    n_undecided = len(voxels)
    stats = {"voxels": int(undecided.numel()), "undecided": n_undecided}
    if not n_undecided:
        return labels, None, stats
    fg, bg, inner, neighbour = _folded(cost_fg, cost_bg, edges, decided_fg, undecided, voxels)
    low, high = voxels.amin(0), voxels.amax(0) + 1
    stats["box"] = [(int(a), int(b)) for a, b in zip(low.tolist(), high.tolist(), strict=True)]
    grouped = int((high - low).prod()) > PACK_RATIO * n_undecided
    if grouped:
        packs = _packs(voxels, neighbour, fg, bg, labels, stats)
    else:
        moved, dest = torch.arange(n_undecided, device=voxels.device), voxels - low
        packs = [(moved, dest, tuple(int(x) for x in high - low))]
    results = []
    for moved, dest, shape in packs:
        # Padding cells: background (their only capacity runs to the sink), no edges.
        packed_sink = torch.ones(shape, dtype=fg.dtype, device=fg.device)
        packed_source = torch.zeros_like(packed_sink)
        packed_edges = torch.zeros((3, *shape), dtype=inner.dtype, device=inner.device)
        at = tuple(dest.T)
        packed_sink[at], packed_source[at] = fg[moved], bg[moved]  # a voxel on the sink side pays its source
        packed_edges[(slice(None), *at)] = inner[:, moved]
        result = nk.maxflow_grid(packed_source.float().contiguous(), packed_sink.float().contiguous(),
                                 packed_edges, backend=backend)
        labels[tuple(voxels[moved].T)] = ~result.sink_side[at]
        results.append(result)
    if not grouped:
        return labels, results[0], stats
    stats.update(packs=len(results), packed_voxels=sum(r.sink_side.numel() for r in results))
    # The packs' flows and rounds summed; ``sink_side`` the background of the whole grid.
    combined = nk.MaxflowResult(sum(r.flow for r in results), ~labels, sum(r.push_rounds for r in results),
                                sum(r.global_relabels for r in results))
    return labels, combined, stats


def _packs(voxels, neighbour, fg, bg, labels, stats):
    """The undecided ``voxels``' 6-connected groups (``neighbour``: (3, N) index of each voxel's undecided
    +neighbour, −1 where none), lone voxels labelled in place by their folded unaries; each larger group's box
    in a pack of its depth class (rounded up to a power of 4), laid out on shelves (:func:`_shelves`). Only the
    groups' own voxels are moved there: their edges lead only to each other (the rest are folded). A list of
    ``(voxel indices, their cells, pack shape)``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(voxels)
    has = neighbour >= 0
    rows = torch.arange(n, device=voxels.device).expand(3, n)[has].cpu().numpy()
    cols = neighbour[has].cpu().numpy()
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    count, group_np = connected_components(graph, directed=False)
    sizes = np.bincount(group_np, minlength=count)
    group = torch.from_numpy(group_np.astype(np.int64) + 1).to(voxels.device)  # labels 1..count, as _shelves
    single = torch.from_numpy(sizes == 1).to(voxels.device)[group - 1]
    lone = voxels[single]
    labels[tuple(lone.T)] = fg[single] < bg[single]  # a lone undecided voxel: every term it has is folded
    stats["groups"] = int(count)
    origin, extents = _group_boxes(voxels, group, count)
    pack_of, place, shapes = _shelves(extents, np.flatnonzero(sizes > 1) + 1)
    moved = torch.nonzero(~single).flatten()
    g = group[moved]
    dest = voxels[moved] - torch.from_numpy(origin).to(voxels.device)[g] + torch.from_numpy(place).to(voxels.device)[g]
    which = torch.from_numpy(pack_of).to(voxels.device)[g]
    return [(moved[which == index], dest[which == index], shape) for index, shape in enumerate(shapes)]


def _shelves(extents: np.ndarray, groups: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, int]]]:
    """A layout of the ``groups``' boxes (``extents`` (n + 1, 3) per label) in a few packed grids, one per
    depth class (the depth rounded up to a power of 4): in each, the boxes sorted by height and placed left
    to right on shelves as tall as their first box, the shelves as wide as the widest box or the square
    root of the boxes' area, whichever is more. ``(pack_of, place, shapes)``: each label's pack (-1: none)
    and (z, y, x) corner in it, and the packs' (depth, height, width)."""
    pack_of = np.full(len(extents), -1, np.int64)
    place = np.zeros((len(extents), 3), np.int64)
    classes: dict[int, list[int]] = {}
    for label in groups:
        depth = 4
        while depth < extents[label, 0]:
            depth *= 4
        classes.setdefault(depth, []).append(int(label))
    shapes = []
    for depth, members in classes.items():
        members.sort(key=lambda label: -extents[label, 1])
        width = max(int(extents[members, 2].max()), math.isqrt(int((extents[members, 1] * extents[members, 2]).sum())))
        x = y = shelf = 0
        for label in members:
            h, w = int(extents[label, 1]), int(extents[label, 2])
            if x + w > width:
                x, y = 0, y + shelf
            if x == 0:
                shelf = h
            pack_of[label], place[label] = len(shapes), (0, y, x)
            x += w
        shapes.append((depth, y + shelf, width))
    return pack_of, place, shapes


def _group_boxes(voxels: torch.Tensor, group: torch.Tensor, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(origin, extent)``, each (n + 1, 3) int64: the bounding box of each labelled group of ``voxels`` (N, 3)
    (``group``: each voxel's label in 1..n; row 0 unused), from the voxels alone (not a scan of the grid)."""
    low = torch.full((n + 1, 3), torch.iinfo(torch.int64).max, dtype=torch.int64, device=voxels.device)
    high = torch.full((n + 1, 3), -1, dtype=torch.int64, device=voxels.device)
    index = group.unsqueeze(1).expand(-1, 3)
    low.scatter_reduce_(0, index, voxels, "amin")
    high.scatter_reduce_(0, index, voxels, "amax")
    low[0] = high[0] = 0
    return low.cpu().numpy(), (high - low + 1).cpu().numpy()


def _bounding_box(mask: torch.Tensor) -> tuple[slice, slice, slice]:
    nz = [torch.nonzero(mask.any(dim=dims)).flatten() for dims in ((1, 2), (0, 2), (0, 1))]
    return tuple(slice(int(i[0]), int(i[-1]) + 1) for i in nz)  # type: ignore[return-value]


def _folded(cost_fg, cost_bg, edges, decided_fg, undecided, voxels):
    """The undecided ``voxels``' problem (N, 3), exact given the decided labels: their unaries with every
    pairwise term to a decided neighbour folded in (the cost of the label that cuts the edge), and each
    voxel's edge to its +neighbour along each axis where that neighbour is undecided too.
    ``(fg (N,), bg (N,), inner (3, N), neighbour (3, N))``, ``neighbour`` the index of that +neighbour in
    ``voxels`` (−1: none, or decided)."""
    shape = undecided.shape
    n = len(voxels)
    at = tuple(voxels.T)
    index = torch.full(shape, -1, dtype=torch.int64, device=voxels.device)
    index[at] = torch.arange(n, device=voxels.device)
    fg, bg = cost_fg[at].clone(), cost_bg[at].clone()
    inner = torch.zeros((3, n), dtype=edges.dtype, device=edges.device)
    neighbour = torch.full((3, n), -1, dtype=torch.int64, device=voxels.device)
    for axis in range(3):
        for step in (1, -1):
            q = voxels.clone()
            q[:, axis] += step
            inside = (q[:, axis] >= 0) & (q[:, axis] < shape[axis])
            q = q[inside]
            mine = torch.nonzero(inside).flatten()
            w = edges[axis][tuple((voxels[mine] if step == 1 else q).T)]  # edge p -> p + e_axis, stored at p
            there = tuple(q.T)
            other = index[there]
            decided = other < 0
            other_fg = decided_fg[there]
            fg.index_add_(0, mine, torch.where(decided & ~other_fg, w, 0))  # neighbour bg: fg cuts the edge
            bg.index_add_(0, mine, torch.where(decided & other_fg, w, 0))  # neighbour fg: bg cuts it
            if step == 1:
                inner[axis, mine] = torch.where(decided, 0, w)
                neighbour[axis, mine] = other
    return fg, bg, inner, neighbour


class EnergyTerms:
    """The parts of the energy that the classifier does not change, kept between cuts of one volume: the
    pairwise edges (fixed by the volume and the settings) and each kind's scribble distance and contrast
    (recomputed only when that kind's lifted voxels change). A selection cuts twice (before and after
    the multi-view refinement) on the same strokes, and a correction adds strokes of one kind only.
    """

    def __init__(self, volume: Volume, config: PostprocessConfig | None = None, *, backend: str | None = None):
        self.volume, self.config, self.backend = volume, config or PostprocessConfig(), backend
        self._edges: torch.Tensor | None = None
        self._contrast_lengths: torch.Tensor | None = None
        self._depths: torch.Tensor | None = None
        # kind -> (the seed voxels, their field): the metric distance, the contrast path (when on)
        self._distances: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        self._contrasts: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}

    @property
    def edges(self) -> torch.Tensor:
        if self._edges is None:
            self._edges = pairwise_edges(self.volume, ibr_features(self.volume), self.config.smoothness,
                                         self.config.sigma)
        return self._edges

    @property
    def contrast_lengths(self) -> torch.Tensor:
        if self._contrast_lengths is None:
            lengths = contrast_lengths(self.volume, ibr_features(self.volume))
            if self.config.pull_min_alpha > 0:  # no edge into a voxel the pull does not cross
                lengths.masked_fill_(~nk.edges_within(self.volume.alpha >= self.config.pull_min_alpha), float("inf"))
            self._contrast_lengths = lengths
        return self._contrast_lengths

    def seed_distance(self, kind: str, seeds: torch.Tensor) -> torch.Tensor:
        """(*shape) metric distance of every voxel to one kind's (N, 3) seed voxels (:func:`seed_distance`), kept
        while they stay."""
        known = self._distances.get(kind)
        if known is None or not torch.equal(known[0], seeds):
            known = (seeds, seed_distance(self.volume, seed_mask(self.volume, seeds), backend=self.backend))
            self._distances[kind] = known
        return known[1]

    def _contrast(self, kind: str, seeds: torch.Tensor) -> torch.Tensor | None:
        """(*shape) the least total [α, RGB] change along a path to one kind's seed voxels (None when
        ``contrast_falloff`` is 0), kept while they stay."""
        if self.config.contrast_falloff <= 0:
            return None
        known = self._contrasts.get(kind)
        if known is None or not torch.equal(known[0], seeds):
            mask = seed_mask(self.volume, seeds)
            # strokes only added (a correction): continued from the earlier field, which bounds the new one
            grew = known is not None and bool(mask[tuple(known[0].T)].all())
            contrast = nk.geodesic_to_seeds(mask, self.contrast_lengths,
                                            tolerance=0.01 * self.config.contrast_falloff,  # the pull to within 1 %
                                            initial=known[1] if grew else None, backend=self.backend)
            known = (seeds, contrast)
            self._contrasts[kind] = known
        return known[1]

    def pulls(self, lifted: Lifted) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(pull_fg, pull_bg, d_fg)``: each kind's seed pull ``exp(−d / λ − c / β)`` (``c`` left out when
        ``contrast_falloff`` is 0) and the metric distance to the foreground seeds."""
        config = self.config
        lam = config.falloff * self.volume.shape[2]  # in lateral voxel units, like the distances
        out = []
        for kind, seeds in (("foreground", lifted.foreground), ("background", lifted.background)):
            distance, contrast = self.seed_distance(kind, seeds), self._contrast(kind, seeds)
            exponent = distance / lam
            if contrast is not None:
                exponent = exponent + contrast / config.contrast_falloff
            out.append((torch.exp(-exponent), distance))
        return out[0][0], out[1][0], out[0][1]

    def costs(self, lifted: Lifted, unary_fg: torch.Tensor, unary_bg: torch.Tensor):
        """``(cost_fg, cost_bg, edges)`` of the energy in the module docstring."""
        config, width = self.config, self.volume.shape[2]
        pull_fg, pull_bg, d_fg = self.pulls(lifted)
        cost_fg = config.w1 * unary_fg + config.w2 * pull_bg
        if config.far > 0:  # voxels far from every foreground stroke need the classifier's evidence
            cost_fg = cost_fg + config.far * (d_fg / (config.far_range * width)).clamp(max=1)
        weight = depth_prior(config, self.volume)
        if weight > 0 and len(lifted.foreground):  # voxels far in depth from the fg strokes need evidence
            cost_fg = cost_fg + weight * self.beyond_depths(lifted.foreground)
        cost_bg = config.w1 * unary_bg + config.w2 * pull_fg
        return cost_fg, cost_bg, self.edges

    def beyond_depths(self, foreground: torch.Tensor) -> torch.Tensor:
        """The depth prior's ramp, broadcastable to the volume's shape: ``min(1, max(0, z / z_hi − 1, z_lo / z − 1)
        / depth_range)``, ``z`` each voxel's depth in the volume's reference camera, ``z_lo`` / ``z_hi`` the 5th / 95th
        percentile of the ``foreground`` stroke voxels' (N, 3) (a few stray lifts do not widen it)."""
        if self._depths is None:
            self._depths = self.volume.voxel_depths(self.volume.camera).clamp(min=1e-6)
        z = self._depths
        strokes = z.expand(self.volume.shape)[tuple(foreground.T)]
        low, high = torch.quantile(strokes, 0.05), torch.quantile(strokes, 0.95)
        return (torch.maximum(z / high - 1, low / z - 1).clamp(min=0) / self.config.depth_range).clamp(max=1)


#: the depth prior's weight by volume (``PostprocessConfig.depth_prior`` = -1): an MPI's, a grid's (not measured: off)
DEPTH_PRIOR_MPI, DEPTH_PRIOR_GRID = 1.0, 0.0


def depth_prior(config: PostprocessConfig, volume: Volume) -> float:
    """The depth prior's weight for ``volume``: ``config.depth_prior``, or at -1 by the volume's kind."""
    if config.depth_prior >= 0:
        return config.depth_prior
    return DEPTH_PRIOR_GRID if volume.any_viewpoint else DEPTH_PRIOR_MPI


def _energy_terms(volume: Volume, lifted: Lifted, unary_fg: torch.Tensor, unary_bg: torch.Tensor,
                  config: PostprocessConfig, backend: str | None):
    return EnergyTerms(volume, config, backend=backend).costs(lifted, unary_fg, unary_bg)


def _solve_reduced(cost_fg, cost_bg, edges_fn, probability, config: PostprocessConfig, backend):
    """Solve on a down-sampled, truncated grid and bring the labels back to full size."""
    d, h, w = cost_fg.shape
    k = max(1, int(config.downsample))
    lo, hi = 0, d
    if 0 < config.planes < d:  # the window of planes holding the most foreground probability
        mass = probability.sum(dim=(1, 2))
        window = torch.nn.functional.conv1d(mass.view(1, 1, -1), mass.new_ones(1, 1, config.planes)).flatten()
        lo = int(window.argmax())
        hi = lo + config.planes

    def pool(x):
        x = x[lo:hi].unsqueeze(0)
        return torch.nn.functional.avg_pool2d(x, k, stride=k, ceil_mode=True)[0] * (k * k)

    labels_small, result, stats = solve(pool(cost_fg), pool(cost_bg), edges_fn(lo, hi, k), backend=backend)
    labels = torch.zeros((d, h, w), dtype=torch.bool, device=cost_fg.device)
    up = labels_small.repeat_interleave(k, 1).repeat_interleave(k, 2)[:, :h, :w]
    labels[lo:hi] = up
    return labels, result, stats


def refine(selection: Selection, lifted: Lifted, config: PostprocessConfig | None = None,
           fixed_bg: torch.Tensor | None = None, *, backend: str | None = None,
           terms: EnergyTerms | None = None) -> torch.Tensor:
    """Post-process a classifier selection: (D, H', W') bool labels minimising the energy.

    ``fixed_bg``: voxels that must be background (e.g. empty space), a hard constraint.
    ``terms``: the energy's stroke-only parts kept from earlier cuts of this volume (their config wins).
    """
    p = selection.probability
    terms = terms or EnergyTerms(selection.volume, config, backend=backend)
    return _minimise(terms, lifted, 1 - p, p, p, fixed_bg, selection.info)


def connected_to_seeds(labels: torch.Tensor, seeds: torch.Tensor, solid: torch.Tensor | None = None,
                       grow: int = 0, *, backend: str | None = None) -> torch.Tensor:
    """(*shape) bool: ``labels`` restricted to their 6-connected components that hold a seed voxel
    (``seeds`` (N, 3) indices, e.g. the foreground strokes'): a part of the selection that no stroke
    reaches through selected voxels — a look-alike elsewhere in the scene — is dropped. Found within the
    selection's bounding box on the labels' device (:func:`nvos_kernels.reached_from_seeds`).

    ``solid`` (*shape) bool, optional: only these voxels join parts (a fitted volume's content, not the
    faint fog it leaves between objects, which would join everything): the components are those of the
    selected solid voxels, and a selected voxel that is not solid stays when it lies within ``grow``
    6-steps (through selected voxels) of a kept component. When no seed is solid, ``solid`` is ignored.
    """
    if not labels.any() or len(seeds) == 0:
        return torch.zeros_like(labels)
    nz = [torch.nonzero(labels.any(dim=dims)).flatten() for dims in ((1, 2), (0, 2), (0, 1))]
    box = tuple(slice(int(i[0]), int(i[-1]) + 1) for i in nz)
    start = torch.tensor([b.start for b in box], device=seeds.device)
    stop = torch.tensor([b.stop for b in box], device=seeds.device)
    inside = seeds[((seeds >= start) & (seeds < stop)).all(1)] - start
    selected = labels[box]
    marks = torch.zeros_like(selected)
    marks[tuple(inside.to(selected.device).T)] = True
    kept = None
    if solid is not None:
        core = _reached(selected & solid[box], marks, backend)
        if core.any():
            kept = core if grow <= 0 else _grown(core, grow, selected)
    if kept is None:
        kept = _reached(selected, marks, backend)
    out = torch.zeros_like(labels)
    out[box] = kept
    return out


def _reached(mask: torch.Tensor, seeds: torch.Tensor, backend: str | None) -> torch.Tensor:
    """The components of ``mask`` holding a ``seeds`` voxel: on a GPU by :func:`nvos_kernels.reached_from_seeds`
    (nothing leaves the device: copying a paper-size selection to the host and labelling it there took 4.4 s of a
    5.1 s graph-cut stage on an H200), on the CPU by SciPy's labelling (2-4x faster there than the work list)."""
    if mask.device.type != "cpu":
        return nk.reached_from_seeds(mask, seeds, backend=backend)
    from scipy import ndimage

    components, _ = ndimage.label(mask.numpy())
    keep = np.unique(components[seeds.numpy()])
    return torch.from_numpy(np.isin(components, keep[keep > 0]))


def _grown(core: torch.Tensor, steps: int, within: torch.Tensor) -> torch.Tensor:
    """``core`` grown by ``steps`` 6-neighbour steps through ``within`` (which holds it)."""
    for _ in range(steps):
        grown = core.clone()
        for axis in range(3):
            n = core.shape[axis]
            if n > 1:
                grown.narrow(axis, 1, n - 1).logical_or_(core.narrow(axis, 0, n - 1))
                grown.narrow(axis, 0, n - 1).logical_or_(core.narrow(axis, 1, n - 1))
        core = grown & within
    return core


def graph_cut_baseline(volume: Volume, lifted: Lifted, config: PostprocessConfig | None = None,
                       fixed_bg: torch.Tensor | None = None, *, backend: str | None = None,
                       chunk: int = 1 << 16) -> torch.Tensor:
    """The 3D graph-cut baseline: nearest-scribble ``v_IBR`` distance as the unary."""
    v = ibr_features(volume).reshape(4, -1).T  # (N, 4)
    fg, bg = v[flat_indices(lifted.foreground, volume.shape)], v[flat_indices(lifted.background, volume.shape)]
    # Voxels fixed to background need no unary: measure the feature distances of the others only.
    todo = torch.arange(len(v), device=v.device) if fixed_bg is None else torch.nonzero(~fixed_bg.reshape(-1)).flatten()
    unary_fg = torch.zeros(len(v), device=v.device)
    unary_bg = torch.zeros(len(v), device=v.device)
    for s in range(0, len(todo), chunk):
        idx = todo[s : s + chunk]
        e_fg = torch.cdist(v[idx], fg).amin(1)
        e_bg = torch.cdist(v[idx], bg).amin(1)
        total = (e_fg + e_bg).clamp_min(1e-12)
        unary_fg[idx] = e_fg / total
        unary_bg[idx] = e_bg / total
    unary_fg, unary_bg = unary_fg.view(volume.shape), unary_bg.view(volume.shape)
    return _minimise(EnergyTerms(volume, config, backend=backend), lifted, unary_fg, unary_bg, unary_bg, fixed_bg, {})


def _minimise(terms: EnergyTerms, lifted, unary_fg, unary_bg, probability, fixed_bg, info):
    config, backend = terms.config, terms.backend
    t0 = time.perf_counter()
    cost_fg, cost_bg, edges = terms.costs(lifted, unary_fg, unary_bg)
    synchronize(cost_fg.device)
    t1 = time.perf_counter()
    if config.downsample <= 1 and config.planes <= 0:
        labels, result, stats = solve(cost_fg, cost_bg, edges, fixed_bg, backend=backend)
    else:
        if fixed_bg is not None:  # a hard constraint inside the energy, so the pooled grid sees it too
            cost_fg = cost_fg + fixed_bg * hard_gap(cost_fg - cost_bg, incident_weight(edges))

        def edges_fn(lo, hi, k):
            # Pairwise weights of the reduced grid: the summed capacities crossing each coarse face.
            e = edges[:, lo:hi]
            return (torch.nn.functional.avg_pool2d(e, k, stride=k, ceil_mode=True) * k).contiguous()

        labels, result, stats = _solve_reduced(cost_fg, cost_bg, edges_fn, probability, config, backend)
        if fixed_bg is not None:
            labels &= ~fixed_bg
    synchronize(labels.device)
    info["graph_cut"] = dict(stats, flow=None if result is None else result.flow,
                             push_rounds=0 if result is None else result.push_rounds,
                             global_relabels=0 if result is None else result.global_relabels,
                             seconds={"energy": t1 - t0, "cut": time.perf_counter() - t1})
    return labels

