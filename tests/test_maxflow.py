"""Exactness of nvos_kernels.maxflow_grid against PyMaxflow (Boykov–Kolmogorov) on the CPU.

Backends come from the shared ``backend`` fixture of ``tests/conftest.py`` (skipped there).
"""

from __future__ import annotations

import pytest
import torch
from conftest import requires

from nvos_kernels import MaxflowResult, maxflow_grid
from nvos_kernels.maxflow import grid_cut_energy, pymaxflow_grid

maxflow = pytest.importorskip("maxflow")  # PyMaxflow: the oracle (dev extra)

pytestmark = pytest.mark.family("maxflow")
TWINNED = ["torch", "taichi"]
#: relative tolerance of flow and energies (float32 capacities, float64 sums); absolute floor
#: relative to the largest capacity, for flows that are (near) zero.
RTOL = 1e-5
ATOL_PER_CAP = 1e-6


def _grid(shape, seed, *, term=1.0, edge=0.5, p_zero=0.0, integer=False, only=None):
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(shape, generator=g) * term
    t = torch.rand(shape, generator=g) * term
    e = torch.rand((3, *shape), generator=g) * edge
    if integer:
        s, t, e = s.round(), t.round(), e.round()
    if p_zero:
        s = s * (torch.rand(shape, generator=g) >= p_zero)
        t = t * (torch.rand(shape, generator=g) >= p_zero)
        e = e * (torch.rand((3, *shape), generator=g) >= p_zero)
    if only == "source":
        t.zero_()
    elif only == "sink":
        s.zero_()
    return s.float(), t.float(), e.float()


def _close(a: float, b: float, scale: float) -> bool:
    return abs(a - b) <= RTOL * abs(b) + ATOL_PER_CAP * scale


def _check_exact(s, t, e, backend):
    ref = pymaxflow_grid(s, t, e)
    got = maxflow_grid(s, t, e, backend=backend)
    scale = max(float(s.max()), float(t.max()), float(e.max()), 1e-30) if s.numel() else 1.0
    assert isinstance(got, MaxflowResult) and got.converged
    assert got.sink_side.shape == s.shape and got.sink_side.dtype == torch.bool
    e_ours = grid_cut_energy(s, t, e, got.sink_side)
    e_ref = grid_cut_energy(s, t, e, ref.sink_side)
    assert _close(got.flow, ref.flow, scale), (got.flow, ref.flow)
    assert _close(e_ours, e_ref, scale), (e_ours, e_ref)
    assert _close(e_ref, ref.flow, scale), (e_ref, ref.flow)  # our energy matches BK's flow
    return got, ref


CASES = {
    # name: (shape, grid kwargs)
    "single_voxel": ((1, 1, 1), {}),
    "line_x": ((1, 1, 17), {}),
    "plane_yx": ((1, 6, 9), {}),
    "plane_zx": ((5, 1, 8), {}),
    "plane_zy": ((7, 6, 1), {}),
    "asym": ((4, 6, 5), {}),
    "asym_big": ((7, 9, 11), {}),
    "zeros": ((6, 7, 8), {"p_zero": 0.5}),
    "mostly_zero": ((6, 7, 8), {"p_zero": 0.9}),
    "source_only": ((5, 6, 7), {"only": "source"}),
    "sink_only": ((5, 6, 7), {"only": "sink"}),
    "strong_edges": ((6, 7, 5), {"term": 1e-3, "edge": 1e3}),
    "weak_edges": ((6, 7, 5), {"term": 1e3, "edge": 1e-3}),
    "huge_range": ((5, 8, 6), {"term": 1e6, "edge": 1.0}),
    "tiny_values": ((5, 8, 6), {"term": 1e-6, "edge": 1e-6}),
    "no_edges": ((4, 5, 6), {"edge": 0.0}),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_matches_pymaxflow(case, backend):
    shape, kw = CASES[case]
    for seed in range(2):
        _check_exact(*_grid(shape, seed, **kw), backend)


def test_integer_capacities_same_labelling(backend):
    """With small-integer capacities every sum is exact, so the labelling itself must match."""
    s, t, e = _grid((6, 8, 7), 3, term=4.0, edge=3.0, integer=True)
    got, ref = _check_exact(s, t, e, backend)
    assert got.flow == ref.flow
    assert torch.equal(got.sink_side, ref.sink_side)


def test_smooth_energy(backend):
    """A post-processing-like energy: smooth unary, contrast-sensitive pairwise."""
    g = torch.Generator().manual_seed(7)
    z = torch.nn.functional.avg_pool3d(
        torch.randn(1, 1, 8, 16, 20, generator=g), 5, 1, 2, count_include_pad=False
    )
    p = torch.sigmoid(z[0, 0] / z.std() * 2)
    e = torch.zeros(3, *p.shape)
    for a in range(3):
        n = p.shape[a]
        diff = p.narrow(a, 1, n - 1) - p.narrow(a, 0, n - 1)
        e[a].narrow(a, 0, n - 1).copy_(0.3 * torch.exp(-(diff**2) / 0.01))
    got, ref = _check_exact(p.contiguous(), (1 - p).contiguous(), e, backend)
    assert float(got.sink_side.float().mean()) not in (0.0, 1.0)  # a real cut


@pytest.mark.parametrize("algorithm", ["fifo", "parallel"])
def test_taichi_cpu_algorithms_match_pymaxflow(algorithm, monkeypatch):
    """The CPU runs the FIFO solver by default; the parallel rounds (CUDA's) are checked here on the CPU too,
    on every case, an integer grid (the same labelling) and a large sparse-excess one with many passes."""
    requires("taichi", "maxflow")
    from nvos_kernels._taichi import maxflow as taichi_maxflow

    monkeypatch.setattr(taichi_maxflow, "CPU_ALGORITHM", algorithm)
    for shape, kw in CASES.values():
        _check_exact(*_grid(shape, 5, **kw), "taichi")
    got, ref = _check_exact(*_grid((6, 8, 7), 3, term=4.0, edge=3.0, integer=True), "taichi")
    assert torch.equal(got.sink_side, ref.sink_side)
    s, t, e = _grid((12, 30, 30), 9, edge=2.0, p_zero=0.6)
    got, _ = _check_exact(s, t, e, "taichi")
    assert got.push_rounds > 1 and got.global_relabels >= 1


def test_fifo_relabels_often_or_rarely_give_the_same_cut(monkeypatch):
    """The FIFO solver's global relabel frequency changes its work, never its cut."""
    requires("taichi", "maxflow")
    from nvos_kernels._taichi import maxflow as taichi_maxflow

    s, t, e = _grid((10, 20, 24), 4, edge=3.0, p_zero=0.3)
    ref = pymaxflow_grid(s, t, e)
    for share in (1e-4, 0.05, 5.0):
        monkeypatch.setattr(taichi_maxflow, "FIFO_RELABEL_SHARE", share)
        got = maxflow_grid(s, t, e, backend="taichi")
        assert _close(got.flow, ref.flow, 3.0)
        assert _close(grid_cut_energy(s, t, e, got.sink_side), ref.flow, 3.0)


def test_backends_agree():
    for b in TWINNED:
        requires(b, "maxflow")
    s, t, e = _grid((5, 9, 8), 11, p_zero=0.3)
    a = maxflow_grid(s, t, e, backend="torch")
    b = maxflow_grid(s, t, e, backend="taichi")
    assert _close(a.flow, b.flow, 1.0)
    assert torch.equal(a.sink_side, b.sink_side)
    assert b.global_relabels >= 1 and b.push_rounds >= 0


def test_ignored_last_slices():
    """edges[a] at the last index along axis a is ignored: garbage there changes nothing."""
    s, t, e = _grid((3, 4, 5), 5)
    e2 = e.clone()
    e2[0, -1] = -7.0
    e2[1, :, -1] = float("nan")
    e2[2, :, :, -1] = 1e9
    a = maxflow_grid(s, t, e, backend="torch")
    b = maxflow_grid(s, t, e2, backend="torch")
    assert a.flow == b.flow and torch.equal(a.sink_side, b.sink_side)


def test_empty_grid():
    r = maxflow_grid(torch.zeros(0, 3, 4), torch.zeros(0, 3, 4), torch.zeros(3, 0, 3, 4))
    assert r.flow == 0.0 and r.sink_side.shape == (0, 3, 4)


def test_docstring_example():
    s = torch.tensor([[[3.0, 0.0]]])
    t = torch.tensor([[[0.0, 2.0]]])
    e = torch.zeros(3, 1, 1, 2)
    e[2, 0, 0, 0] = 1.0
    for b in TWINNED:
        requires(b, "maxflow")
        r = maxflow_grid(s, t, e, backend=b)
        assert r.flow == 1.0 and r.sink_side.flatten().tolist() == [False, True]


def _good():
    return torch.ones(2, 3, 4), torch.ones(2, 3, 4), torch.ones(3, 2, 3, 4)


@pytest.mark.parametrize(
    "which, bad, match",
    [
        ("source", torch.ones(2, 3), r"source must be \(Z, Y, X\), got shape \(2, 3\)"),
        ("sink", torch.ones(2, 3, 5), r"sink must have source's shape \(2, 3, 4\), got \(2, 3, 5\)"),
        (
            "edges",
            torch.ones(2, 2, 3, 4),
            r"edges must be \(3, Z, Y, X\) = \(3, 2, 3, 4\), got \(2, 2, 3, 4\)",
        ),
        (
            "source",
            torch.ones(2, 3, 4, dtype=torch.float64),
            r"source must have dtype in \(float32\), got float64",
        ),
        ("sink", torch.full((2, 3, 4), -1.0), r"sink must hold non-negative capacities, got minimum -1"),
        (
            "source",
            torch.full((2, 3, 4), float("nan")),
            r"source must hold finite capacities, got 24 non-finite",
        ),
        ("edges", torch.full((3, 2, 3, 4), float("inf")), r"edges\[0\] must hold finite capacities"),
    ],
)
def test_bad_inputs(which, bad, match):
    args = dict(zip(("source", "sink", "edges"), _good(), strict=True))
    args[which] = bad
    with pytest.raises(ValueError, match=match):
        maxflow_grid(**args, backend="torch")


def test_bad_edge_in_used_part():
    s, t, e = _good()
    e[2, 1, 2, 0] = -0.5
    with pytest.raises(ValueError, match=r"edges\[2\] must hold non-negative capacities, got minimum -0.5"):
        maxflow_grid(s, t, e, backend="torch")


def test_not_a_tensor():
    _, t, e = _good()
    with pytest.raises(TypeError, match="source must be a torch.Tensor"):
        maxflow_grid([[[1.0]]], t, e)
