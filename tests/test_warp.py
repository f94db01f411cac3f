"""Warp-specific behaviour: selection and absence of the backend, zero-copy interop, streams.

The numerical tests of every family run on Warp through the shared ``backend`` fixture; this
module covers what only Warp has (and the maxflow checks that ``test_maxflow.py`` runs on its
own ``TWINNED`` list).
"""

from __future__ import annotations

import importlib.util

import pytest
import torch
from conftest import assert_close, requires, seeded

import nvos_kernels
from nvos_kernels import BackendError, _backend, composite, maxflow_grid, transmittance, warp_planes

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def test_missing_warp_is_a_clear_error(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        _backend.importlib.util, "find_spec", lambda name, *a: None if name == "warp" else real(name, *a)
    )
    monkeypatch.setattr(_backend, "_resolved", {})  # forget the answers given while warp was installed
    assert nvos_kernels.available_backends()["warp"] == "not installed (pip install nvos[warp])"
    with pytest.raises(BackendError, match=r"backend 'warp' is not installed \(pip install nvos\[warp\]\)"):
        transmittance(torch.rand(2, 3, 4), backend="warp")
    monkeypatch.setenv("NVOS_BACKEND", "warp")
    with pytest.raises(BackendError, match="not installed"):
        transmittance(torch.rand(2, 3, 4))


def test_warp_without_its_cpu_compiler_is_a_clear_error(monkeypatch):
    requires("warp", "march")
    import warp as wp

    monkeypatch.setattr(wp, "is_cpu_available", lambda: False)
    with pytest.raises(BackendError, match="Warp's CPU backend is not available here"):
        transmittance(torch.rand(2, 3, 4), backend="warp")


def test_env_selects_warp(monkeypatch):
    requires("warp", "march")
    monkeypatch.setenv("NVOS_BACKEND", "warp")
    assert _backend.dispatch("march", "transmittance", None).__module__ == "nvos_kernels._warp.march"


def test_zero_copy():
    requires("warp", "march")
    from nvos_kernels._warp import common

    t = torch.rand(3, 4, 5)
    common.init(t.device)
    assert common.array(t).ptr == t.data_ptr()
    b = torch.zeros(2, 3, dtype=torch.bool)
    assert common.array(b).ptr == b.data_ptr()


def test_maxflow_warp_agrees_with_taichi_and_twin():
    requires("warp", "maxflow")
    g = seeded(11)
    s, t = torch.rand(5, 9, 8, generator=g), torch.rand(5, 9, 8, generator=g)
    e = torch.rand(3, 5, 9, 8, generator=g) * (torch.rand(3, 5, 9, 8, generator=g) > 0.3)
    w = maxflow_grid(s, t, e, backend="warp")
    want = maxflow_grid(s, t, e, backend="torch")
    assert abs(w.flow - want.flow) <= 1e-5 * abs(want.flow)
    assert torch.equal(w.sink_side, want.sink_side)
    assert w.global_relabels >= 1 and w.push_rounds >= 0 and w.stats["bfs_sweeps"] >= 1


def test_maxflow_docstring_example():
    requires("warp", "maxflow")
    s, t = torch.tensor([[[3.0, 0.0]]]), torch.tensor([[[0.0, 2.0]]])
    e = torch.zeros(3, 1, 1, 2)
    e[2, 0, 0, 0] = 1.0
    r = maxflow_grid(s, t, e, backend="warp")
    assert r.flow == 1.0 and r.sink_side.flatten().tolist() == [False, True]


def test_warp_refuses_homography_gradients():
    requires("warp", "composite")
    H = torch.eye(3).repeat(2, 1, 1).requires_grad_()
    with pytest.raises(ValueError, match="differentiable w.r.t. alpha and values only"):
        composite(torch.rand(2, 3, 4), torch.rand(1, 2, 3, 4), H, (3, 4), backend="warp")


@needs_cuda
def test_cuda_on_a_side_stream_matches_twin():
    """Launches go on torch's current stream: results are ready in stream order, no sync."""
    requires("warp", "composite")
    g = seeded(5)
    alpha = torch.rand(6, 7, 9, generator=g).cuda()
    values = torch.rand(3, 6, 7, 9, generator=g).cuda()
    src = torch.rand(2, 7, 9, generator=g).cuda()
    H = torch.eye(3).repeat(6, 1, 1).cuda()
    H[:, 0, 2] = torch.linspace(-1.5, 1.5, 6)
    side = torch.cuda.Stream()
    with torch.cuda.stream(side):
        got = composite(alpha, values, H, (7, 9), backend="warp")
        warped, valid = warp_planes(src, H, (7, 9), backend="warp")
        got = [x.clone() for x in got]
    side.synchronize()
    for a, b in zip(got, composite(alpha, values, H, (7, 9), backend="torch"), strict=True):
        assert_close(a, b)
    ref = warp_planes(src, H, (7, 9), backend="torch")
    assert_close(warped, ref[0])
    assert torch.equal(valid, ref[1])


@needs_cuda
def test_cuda_maxflow_matches_cpu():
    requires("warp", "maxflow")
    g = seeded(2)
    s, t = torch.rand(6, 10, 12, generator=g), torch.rand(6, 10, 12, generator=g)
    e = torch.rand(3, 6, 10, 12, generator=g)
    a = maxflow_grid(s, t, e, backend="torch")  # the CPU reference (Warp's own CPU backend may be absent)
    b = maxflow_grid(s.cuda(), t.cuda(), e.cuda(), backend="warp")
    assert abs(a.flow - b.flow) <= 1e-5 * abs(a.flow)
    assert torch.equal(a.sink_side, b.sink_side.cpu())
