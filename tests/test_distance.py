"""nvos_kernels.distance_to_seeds against scipy's EDT (uniform spacing) and brute force (irregular);
nvos_kernels.geodesic_to_seeds against Dijkstra on the 6-connected grid (edges of length +inf: none);
nvos_kernels.reached_from_seeds against scipy's connected components.

Backends come from the shared ``backend`` fixture of ``tests/conftest.py`` (skipped there).
"""

from __future__ import annotations

import heapq

import pytest
import torch
from conftest import assert_close, requires

from nvos_kernels import distance_to_seeds, edges_within, geodesic_to_seeds, reached_from_seeds

pytestmark = pytest.mark.family("distance")
TWINNED = ["torch", "taichi"]


def _brute(seeds, cz, cy, cx):
    pts = torch.stack(torch.meshgrid(cz.double(), cy.double(), cx.double(), indexing="ij"), -1).reshape(-1, 3)
    src = pts[seeds.reshape(-1)]
    if src.numel() == 0:
        return torch.full(seeds.shape, float("inf"))
    return torch.cdist(pts, src).min(dim=1).values.reshape(seeds.shape).float()


def _seeds(shape, seed, p=0.05):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(shape, generator=g) < p


def _irregular(n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.cumsum(0.1 + 3 * torch.rand(n, generator=g), 0) - 5.0


@pytest.mark.parametrize("shape", [(1, 1, 1), (1, 1, 9), (5, 1, 7), (4, 6, 5), (9, 7, 11)])
def test_uniform_matches_scipy(shape, backend):
    ndimage = pytest.importorskip("scipy.ndimage")
    seeds = _seeds(shape, 0, p=0.1)
    seeds.view(-1)[0] = True
    spacing = (2.5, 1.0, 0.5)
    cz, cy, cx = (torch.arange(n, dtype=torch.float32) * s + 3 for n, s in zip(shape, spacing, strict=True))
    want = torch.from_numpy(ndimage.distance_transform_edt(~seeds.numpy(), sampling=spacing)).float()
    got = distance_to_seeds(seeds, cz, cy, cx, backend=backend)
    assert got.dtype == torch.float32 and got.shape == shape
    assert_close(got, want)


@pytest.mark.parametrize("p", [0.002, 0.03, 0.5])
def test_irregular_matches_brute_force(p, backend):
    shape = (7, 10, 13)
    seeds = _seeds(shape, 1, p=p)
    seeds[3, 4, 5] = True
    cz, cy, cx = _irregular(7, 2), _irregular(10, 3), _irregular(13, 4)
    got = distance_to_seeds(seeds, cz, cy, cx, backend=backend)
    assert_close(got, _brute(seeds, cz, cy, cx))
    assert bool((got[seeds] == 0).all())


def test_single_seed_convention(backend):
    """Axis order pinned on an asymmetric grid: z, y, x coordinates go with dims 0, 1, 2."""
    seeds = torch.zeros(2, 3, 4, dtype=torch.bool)
    seeds[0, 0, 0] = True
    cz, cy, cx = (
        torch.tensor([0.0, 100.0]),
        torch.tensor([0.0, 10.0, 20.0]),
        torch.tensor([0.0, 1.0, 2.0, 3.0]),
    )
    got = distance_to_seeds(seeds, cz, cy, cx, backend=backend)
    assert got[1, 0, 0] == 100.0 and got[0, 2, 0] == 20.0 and got[0, 0, 3] == 3.0
    torch.testing.assert_close(got[1, 2, 3], torch.tensor((100.0**2 + 400 + 9) ** 0.5))


def test_no_seeds_is_inf(backend):
    seeds = torch.zeros(3, 4, 5, dtype=torch.bool)
    c = [torch.arange(n, dtype=torch.float32) for n in seeds.shape]
    assert bool(torch.isinf(distance_to_seeds(seeds, *c, backend=backend)).all())


def test_empty_grid():
    out = distance_to_seeds(
        torch.zeros(0, 2, 3, dtype=torch.bool), torch.zeros(0), torch.arange(2.0), torch.arange(3.0)
    )
    assert out.shape == (0, 2, 3)


def test_docstring_example():
    s = torch.zeros(1, 1, 4, dtype=torch.bool)
    s[0, 0, 0] = True
    one = torch.zeros(1)
    for b in TWINNED:
        requires(b, "distance")
        got = distance_to_seeds(s, one, one, torch.tensor([0.0, 1.0, 3.0, 7.0]), backend=b)
        assert got.flatten().tolist() == [0.0, 1.0, 3.0, 7.0]


@pytest.mark.parametrize(
    "args, match",
    [
        ((torch.zeros(2, 3), None, None, None), r"seeds must be \(Z, Y, X\), got shape \(2, 3\)"),
        ((torch.zeros(2, 3, 4), None, None, None), r"seeds must have dtype bool, got float32"),
        (
            (None, torch.zeros(3), None, None),
            r"coords_z must have one coordinate per voxel along its axis \(2,\), got \(3,\)",
        ),
        ((None, None, torch.tensor([0.0, 1.0, 1.0]), None), r"coords_y must be strictly increasing"),
        ((None, None, None, torch.tensor([0.0, 1.0, float("nan"), 3.0])), r"coords_x must be finite"),
        ((None, None, None, torch.zeros(4, 1)), r"coords_x must be \(4,\), got shape \(4, 1\)"),
    ],
)
def test_bad_inputs(args, match):
    good = (torch.ones(2, 3, 4, dtype=torch.bool), torch.arange(2.0), torch.arange(3.0), torch.arange(4.0))
    args = tuple(g if a is None else a for a, g in zip(args, good, strict=True))
    with pytest.raises(ValueError, match=match):
        distance_to_seeds(*args, backend="torch")


def _dijkstra(seeds, lengths):
    """Reference shortest paths over the 6-connected grid, one heap."""
    shape = seeds.shape
    best = torch.full(shape, float("inf"), dtype=torch.float64)
    heap = [(0.0, tuple(int(v) for v in index)) for index in seeds.nonzero()]
    while heap:
        dist, voxel = heapq.heappop(heap)
        if dist >= best[voxel]:
            continue
        best[voxel] = dist
        for axis in range(3):
            for step in (-1, 1):
                other = list(voxel)
                other[axis] += step
                if not 0 <= other[axis] < shape[axis]:
                    continue
                lower = voxel if step == 1 else tuple(other)
                heapq.heappush(heap, (dist + float(lengths[(axis, *lower)]), tuple(other)))
    return best.float()


@pytest.mark.parametrize("shape, p", [((1, 1, 6), 0.2), ((4, 6, 5), 0.03), ((7, 9, 8), 0.01), ((5, 8, 9), 0.3)])
def test_geodesic_matches_dijkstra(shape, p, backend):
    seeds = _seeds(shape, 5, p=p)
    seeds.view(-1)[-1] = True
    g = torch.Generator().manual_seed(6)
    # lengths spread over two orders of magnitude, so shortest paths wind and need several passes
    lengths = torch.rand((3, *shape), generator=g) ** 4 * 10
    got = geodesic_to_seeds(seeds, lengths, backend=backend)
    assert got.dtype == torch.float32 and got.shape == shape
    assert_close(got, _dijkstra(seeds, lengths))
    assert bool((got[seeds] == 0).all())


def test_sweep_order_by_device_and_size():
    """The default order by device; the int32-indexed orders only below 2³¹ voxels (chosen: the sweeps
    instead; asked for: a clear error)."""
    from nvos_kernels._sweeps import sweep_order

    cpu, cuda, big = torch.device("cpu"), torch.device("cuda"), 2**31
    assert [sweep_order(cpu, None, 10), sweep_order(cuda, None, 10)] == ["worklist", "frontier"]
    assert [sweep_order(cpu, None, big), sweep_order(cuda, None, big)] == ["raster", "lines"]
    assert sweep_order(cpu, "lines", big) == "lines"
    with pytest.raises(ValueError, match="int32"):
        sweep_order(cuda, "frontier", big)


@pytest.mark.parametrize("backend_name", ["taichi", "warp"])
def test_geodesic_line_sweeps_of_cuda_match_the_serial_scans(backend_name):
    """The CUDA order (six line sweeps a pass, one thread per line, neighbours read while others write them)
    run on the CPU: the same distances as the serial scans; an unknown order is refused."""
    requires(backend_name, "distance")
    import importlib

    module = importlib.import_module(f"nvos_kernels._{backend_name}.distance")
    seeds = _seeds((4, 6, 7), 8, p=0.03)
    seeds[2, 3, 3] = True
    lengths = torch.rand((3, 4, 6, 7), generator=torch.Generator().manual_seed(9)) ** 4 * 10
    start = torch.where(seeds, 0.0, float("inf"))
    got = module.geodesic_to_seeds(start, lengths, 64, 0.0, sweep="lines")
    assert_close(got, _dijkstra(seeds, lengths))
    with pytest.raises(ValueError, match="sweep"):
        module.geodesic_to_seeds(start, lengths, 64, 0.0, sweep="wavefronts")


def _correction(seed: int, p: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(lengths, earlier, later)`` on a (5, 8, 9) grid: heavy-tailed random edge lengths (``seed``), seeds at
    rate ``p`` (``seed + 1``) and the voxel (0, 0, 0), and those seeds with two more (a correction's)."""
    shape = (5, 8, 9)
    lengths = torch.rand((3, *shape), generator=torch.Generator().manual_seed(seed)) ** 4 * 10
    earlier = _seeds(shape, seed + 1, p=p)
    earlier[0, 0, 0] = True
    later = earlier.clone()
    later[4, 6, 7] = later[2, 7, 1] = True
    return lengths, earlier, later


@pytest.mark.parametrize("backend_name", ["taichi", "warp"])
@pytest.mark.parametrize("pool", [None, 0])
def test_geodesic_worklist_from_an_earlier_field_matches_dijkstra(backend_name, pool, monkeypatch):
    """The CPU's order when resuming (a correction adds seeds): the bucketed work list from the voxels the new
    seeds lower, exact; with its pool of entries run out (16 of them), the raster passes finish from there."""
    requires(backend_name, "distance")
    import importlib

    import nvos_kernels._sweeps as sweeps

    module = importlib.import_module(f"nvos_kernels._{backend_name}.distance")
    if pool is not None:
        monkeypatch.setattr(sweeps, "ENTRIES_PER_VOXEL", pool)
    lengths, earlier, later = _correction(12, p=0.02)
    before = module.geodesic_to_seeds(torch.where(earlier, 0.0, float("inf")), lengths, 64, 0.0)
    start = torch.minimum(torch.where(later, 0.0, float("inf")), before)
    got = module.geodesic_to_seeds(start, lengths, 64, 0.0, sweep="worklist")
    assert_close(got, _dijkstra(later, lengths))
    assert int((before > got + 0.1).sum()) > 10  # the new seeds lowered a part of the grid
    # from scratch too (the seeds queued), and what the CPU picks by default
    assert_close(module.geodesic_to_seeds(torch.where(later, 0.0, float("inf")), lengths, 64, 0.0,
                                          sweep="worklist"), _dijkstra(later, lengths))
    assert_close(module.geodesic_to_seeds(start, lengths, 64, 0.0), _dijkstra(later, lengths))


@pytest.mark.parametrize("backend_name", ["taichi", "warp"])
@pytest.mark.parametrize("span", [None, 0.2])
def test_geodesic_frontier_matches_dijkstra_from_scratch_and_resumed(backend_name, span, monkeypatch):
    """CUDA's order (rounds of parallel relaxation from the voxels that can lower a neighbour, each round listing
    the voxels it lowered, near–far), exact from scratch and from an earlier field; two rounds a chunk, so the
    host's look at the list's length and the lists' restart between chunks run many times, and with a span of
    0.2 mean edges dozens of epochs move voxels through the far list."""
    requires(backend_name, "distance")
    import importlib

    import nvos_kernels._sweeps as sweeps

    module = importlib.import_module(f"nvos_kernels._{backend_name}.distance")
    monkeypatch.setattr(sweeps, "FRONTIER_CHUNK", 2)
    if backend_name == "warp":  # threads striding each round's list, as on CUDA
        monkeypatch.setattr(module, "FRONTIER_CPU_THREADS", 3)
    if span is not None:
        monkeypatch.setattr(sweeps, "FRONTIER_SPAN", span)
    lengths, earlier, later = _correction(14, p=0.01)
    fresh = module.geodesic_to_seeds(torch.where(earlier, 0.0, float("inf")), lengths, 64, 0.0, sweep="frontier")
    assert_close(fresh, _dijkstra(earlier, lengths))
    start = torch.minimum(torch.where(later, 0.0, float("inf")), fresh)
    got = module.geodesic_to_seeds(start, lengths, 64, 0.0, sweep="frontier")
    assert_close(got, _dijkstra(later, lengths))
    assert int((fresh > got + 0.1).sum()) > 10  # the new seeds lowered a part of the grid
    # every edge 0 (no bound: one epoch), and a few long edges among zeros (the span's floor)
    flat = torch.zeros_like(lengths)
    assert float(module.geodesic_to_seeds(torch.where(earlier, 0.0, float("inf")), flat, 64, 0.0,
                                          sweep="frontier").max()) == 0
    flat[2, :, :, 4] = 1000.0
    assert_close(module.geodesic_to_seeds(torch.where(earlier, 0.0, float("inf")), flat, 64, 0.0, sweep="frontier"),
                 _dijkstra(earlier, flat))


@pytest.mark.parametrize("backend_name", ["taichi", "warp"])
@pytest.mark.parametrize("sweep", ["worklist", "frontier", "raster", "lines"])
def test_geodesic_edges_of_infinite_length_are_no_edges(backend_name, sweep):
    """Every order of every kernel backend with a third of the edges absent (+inf): Dijkstra's distances, inf
    where no path is left; the work list's buckets and the frontier's span come from the finite edges."""
    requires(backend_name, "distance")
    import importlib

    module = importlib.import_module(f"nvos_kernels._{backend_name}.distance")
    g = torch.Generator().manual_seed(21)
    lengths = torch.rand((3, 5, 8, 9), generator=g) ** 4 * 10
    lengths[torch.rand(lengths.shape, generator=g) < 0.35] = float("inf")
    seeds = _seeds((5, 8, 9), 22, p=0.01)
    seeds[0, 0, 0] = True
    got = module.geodesic_to_seeds(torch.where(seeds, 0.0, float("inf")), lengths, 500, 0.0, sweep=sweep)
    want = _dijkstra(seeds, lengths)
    assert bool(torch.isinf(want).any()) and bool(torch.isfinite(want).sum() > 20)  # cut off and reached both
    assert torch.equal(torch.isinf(got), torch.isinf(want))
    assert_close(got[torch.isfinite(want)], want[torch.isfinite(want)])


def test_edges_within_a_mask():
    mask = torch.zeros(2, 3, 4, dtype=torch.bool)
    mask[1, 1, 1:3] = mask[0, 1, 1] = True
    within = edges_within(mask)
    assert within.shape == (3, 2, 3, 4) and int(within.sum()) == 2
    assert within[2, 1, 1, 1] and within[0, 0, 1, 1]  # along x inside row (1, 1); along z at (·, 1, 1)


@pytest.mark.parametrize("shape, p", [((6, 7, 8), 0.55), ((9, 12, 10), 0.4), ((1, 1, 9), 0.7)])
def test_reached_from_seeds_is_the_components_holding_a_seed(shape, p, backend):
    """Against scipy's 6-connected components: a component with a seed inside the mask is kept whole, one with
    none is dropped, a seed outside the mask reaches nothing."""
    from scipy import ndimage

    g = torch.Generator().manual_seed(31)
    mask = torch.rand(shape, generator=g) < p
    seeds = torch.rand(shape, generator=g) < 0.02
    seeds.view(-1)[0] = True
    components, _ = ndimage.label(mask.numpy())
    keep = torch.from_numpy(components[(seeds & mask).numpy()])
    want = torch.isin(torch.from_numpy(components), keep[keep > 0])
    got = reached_from_seeds(mask, seeds, backend=backend)
    assert got.dtype == torch.bool and torch.equal(got, want)
    assert 0 < int(got.sum()) < int(mask.sum()) or shape == (1, 1, 9)
    assert not reached_from_seeds(mask, torch.zeros_like(mask), backend=backend).any()
    with pytest.raises(ValueError, match="must have the shape of mask"):
        reached_from_seeds(mask, seeds[..., :-1], backend=backend)


def test_geodesic_passes_are_an_upper_bound_when_they_run_out(backend):
    """A serpentine corridor turns more often than one pass's octant orders can follow: one pass cannot finish,
    and what it returns is never too short — the passes of the torch twin and of the kernel backends' raster
    order (theirs for grids of 2³¹ voxels or more). The kernel backends' default order (the work list) is
    exact whatever the passes and tolerance."""
    import importlib

    seeds = torch.zeros(1, 33, 5, dtype=torch.bool)
    seeds[0, 0, 0] = True
    lengths = torch.ones(3, 1, 33, 5)
    lengths[1, 0, ::2, 1:] = 100.0  # walls between rows, open at alternating ends: a serpentine path
    lengths[1, 0, 2::4, 1:], lengths[1, 0, 2::4, :-1] = 1.0, 100.0
    exact = _dijkstra(seeds, lengths)

    def by_passes(max_passes: int = 64, tolerance: float = 0.0) -> torch.Tensor:
        if backend == "torch":
            return geodesic_to_seeds(seeds, lengths, max_passes=max_passes, tolerance=tolerance, backend=backend)
        module = importlib.import_module(f"nvos_kernels._{backend}.distance")
        return module.geodesic_to_seeds(torch.where(seeds, 0.0, float("inf")), lengths, max_passes, tolerance,
                                        sweep="raster")

    once = by_passes(max_passes=1)
    assert bool((once >= exact - 1e-4).all()) and bool((once > exact + 1).any())
    assert_close(by_passes(), exact)
    # a tolerance stops early too, never below the distance: after the first pass (which reaches voxels
    # first, an infinite fall) no voxel falls by 1000, so two passes run
    loose = by_passes(tolerance=1000.0)
    assert bool((loose >= exact - 1e-4).all()) and bool((loose > exact + 1).any())
    assert torch.equal(loose, by_passes(max_passes=2))
    if backend != "torch":
        assert_close(geodesic_to_seeds(seeds, lengths, max_passes=1, tolerance=1000.0, backend=backend), exact)


def test_geodesic_from_the_distances_of_fewer_seeds_is_the_same(backend):
    """A correction adds seeds: starting from the earlier seeds' distances gives the fresh result, in fewer passes."""
    shape = (5, 8, 9)
    lengths = torch.rand((3, *shape), generator=torch.Generator().manual_seed(10)) ** 4 * 10
    earlier = torch.zeros(shape, dtype=torch.bool)
    earlier[1, 2, 3] = True
    later = earlier.clone()
    later[3, 6, 7] = True
    before = geodesic_to_seeds(earlier, lengths, backend=backend)
    fresh = geodesic_to_seeds(later, lengths, backend=backend)
    resumed = geodesic_to_seeds(later, lengths, initial=before, backend=backend)
    assert_close(resumed, fresh)
    assert_close(resumed, _dijkstra(later, lengths))
    assert bool((before >= fresh).all()) and int((before > fresh + 0.1).sum()) > 10  # the new seed mattered
    assert torch.equal(before, geodesic_to_seeds(earlier, lengths, backend=backend))  # initial left alone


def test_geodesic_no_seeds_is_inf_and_empty_grid(backend):
    assert bool(torch.isinf(geodesic_to_seeds(torch.zeros(2, 3, 4, dtype=torch.bool), torch.ones(3, 2, 3, 4),
                                              backend=backend)).all())
    assert geodesic_to_seeds(torch.zeros(0, 3, 4, dtype=torch.bool), torch.ones(3, 0, 3, 4)).shape == (0, 3, 4)


def test_geodesic_docstring_example():
    s = torch.zeros(1, 1, 4, dtype=torch.bool)
    s[0, 0, 0] = True
    lengths = torch.zeros(3, 1, 1, 4)
    lengths[2, 0, 0] = torch.tensor([1.0, 0.5, 2.0, 0.0])
    for b in TWINNED:
        requires(b, "distance")
        assert geodesic_to_seeds(s, lengths, backend=b).flatten().tolist() == [0.0, 1.0, 1.5, 3.5]


@pytest.mark.parametrize(
    "seeds, lengths, kwargs, match",
    [
        (None, torch.ones(3, 2, 3), {}, r"lengths must be \(3, Z, Y, X\), got shape \(3, 2, 3\)"),
        (None, torch.ones(3, 2, 3, 5), {}, r"lengths must be \(3, Z, Y, X\) = \(3, 2, 3, 4\) for seeds \(2, 3, 4\)"),
        (None, torch.ones(3, 2, 3, 4, dtype=torch.float64), {}, r"lengths must have dtype in \(float32\)"),
        (None, -torch.ones(3, 2, 3, 4), {}, r"lengths must be non-negative \(\+inf: no edge\), without NaN"),
        (None, torch.full((3, 2, 3, 4), float("nan")), {}, r"lengths must be non-negative \(\+inf: no edge\)"),
        (None, None, {"max_passes": 0}, r"max_passes must be an int >= 1, got 0"),
        (None, None, {"tolerance": -1.0}, r"tolerance must be a finite number >= 0, got -1.0"),
        (torch.ones(2, 3, 4), None, {}, r"seeds must have dtype bool, got float32"),
        (None, None, {"initial": torch.zeros(2, 3, 5)},
         r"initial must match seeds \(2, 3, 4\) on cpu, got \(2, 3, 5\)"),
        (None, None, {"initial": -torch.ones(2, 3, 4)}, r"initial must be non-negative distances"),
    ],
)
def test_geodesic_bad_inputs(seeds, lengths, kwargs, match):
    seeds = torch.ones(2, 3, 4, dtype=torch.bool) if seeds is None else seeds
    lengths = torch.ones(3, 2, 3, 4) if lengths is None else lengths
    with pytest.raises(ValueError, match=match):
        geodesic_to_seeds(seeds, lengths, backend="torch", **kwargs)
