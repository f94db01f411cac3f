"""composite family: front-to-back over-compositing, and its gradients.

(a) every backend against a per-pixel Python loop; (b) against the torch twin on seeded
random, asymmetric, empty and degenerate inputs; (c) gradients against the twin's autograd,
and ``torch.autograd.gradcheck`` in float64 of each backend's own backward; (d) bad inputs.
Values are drawn in [-1, 1] so that early termination (T < 1e-6) stays inside ``TOL``.
"""

from __future__ import annotations

import pytest
import torch
from conftest import assert_close, bilinear_at, camera_h, project, seeded

from nvos_kernels import composite

pytestmark = pytest.mark.family("composite")

DTYPES = (torch.float32, torch.float64)


def loop_composite(alpha, values, H, out_hw):
    """Per-pixel Python loop over planes: out = Σ_d T_d α_d v_d, opacity = Σ_d T_d α_d."""
    c, d = values.shape[:2]
    h, w = out_hw
    image = torch.zeros((c, h, w), dtype=torch.float64)
    opacity = torch.zeros((h, w), dtype=torch.float64)
    for v in range(h):
        for u in range(w):
            t = 1.0
            for k in range(d):
                if H is None:
                    a, vals = float(alpha[k, v, u]), [float(values[j, k, v, u]) for j in range(c)]
                else:
                    x, y, front = project(H[k], u, v)
                    a = bilinear_at(alpha[k], x, y) if front else 0.0
                    vals = [bilinear_at(values[j, k], x, y) if front else 0.0 for j in range(c)]
                for j in range(c):
                    image[j, v, u] += t * a * vals[j]
                opacity[v, u] += t * a
                t *= 1 - a
    return image, opacity


@pytest.mark.parametrize("use_h", [False, True], ids=["reference-view", "other-camera"])
def test_composite_equals_python_loop(backend, use_h):
    g = seeded(0)
    alpha = torch.rand(4, 5, 6, generator=g, dtype=torch.float64)
    values = torch.rand(3, 4, 5, 6, generator=g, dtype=torch.float64) * 2 - 1
    H, out_hw = (camera_h(4), (3, 8)) if use_h else (None, (5, 6))
    image, opacity = composite(alpha, values, H, out_hw, backend=backend)
    want_image, want_opacity = loop_composite(alpha, values, H, out_hw)
    assert_close(image, want_image)
    assert_close(opacity, want_opacity)


def test_golden_values(backend):
    a = torch.tensor([0.5, 1.0, 0.7]).view(3, 1, 1)
    v = torch.tensor([2.0, 4.0, 100.0]).view(1, 3, 1, 1)
    image, opacity = composite(a, v, backend=backend)
    assert image.item() == 3.0 and opacity.item() == 1.0  # the plane behind an opaque one is hidden


# ----------------------------------------------------------------------------------------
# (b) against the torch twin

# (C, D, H_mpi, W_mpi, camera (H, W) or None, alpha kind)
CASES = {
    "rgb": (3, 6, 5, 9, None, "random"),
    "wide": (5, 6, 3, 37, None, "random"),  # two groups of CPU lanes and 5 columns left over
    "wide-opaque": (2, 5, 2, 35, None, "ones"),  # lanes that stop at once
    "lanes-exact": (3, 4, 3, 32, None, "random"),  # whole groups of CPU lanes, no column left over
    "rgb-camera": (3, 5, 7, 6, (4, 10), "random"),
    "mask": (1, 8, 4, 3, None, "random"),
    "features": (9, 4, 3, 5, None, "random"),  # more channels than one thread block (4)
    "features-camera": (6, 3, 6, 5, (5, 3), "random"),
    "all-transparent": (2, 4, 3, 5, None, "zeros"),
    "all-opaque": (2, 4, 3, 5, None, "ones"),
    "all-opaque-camera": (2, 4, 6, 6, (5, 4), "ones"),
    "dense": (2, 40, 3, 4, None, "dense"),  # early termination happens
    "rays-leave-volume": (2, 5, 6, 7, (9, 10), "random"),
    "sees-none": (2, 4, 5, 5, (3, 3), "random"),
    "behind-camera": (2, 4, 6, 6, (5, 7), "random"),
    "C=0": (0, 3, 4, 5, None, "random"),
    "D=0": (2, 0, 3, 4, None, "random"),
    "H=0": (2, 3, 0, 4, None, "random"),
    "D=0-camera": (2, 0, 3, 4, (2, 5), "random"),
    "empty-camera": (2, 3, 4, 4, (0, 5), "random"),
}


def make_case(case, dtype):
    c, d, h, w, cam, kind = CASES[case]
    g = seeded(sum(map(ord, case)))
    alpha = {
        "random": lambda: torch.rand(d, h, w, generator=g, dtype=torch.float64),
        "zeros": lambda: torch.zeros(d, h, w, dtype=torch.float64),
        "ones": lambda: torch.ones(d, h, w, dtype=torch.float64),
        "dense": lambda: 0.3 + 0.7 * torch.rand(d, h, w, generator=g, dtype=torch.float64),
    }[kind]()
    values = torch.rand(c, d, h, w, generator=g, dtype=torch.float64) * 2 - 1
    H = None
    if cam is not None:
        if case == "rays-leave-volume":
            H = camera_h(d, scale=1.3, shift=(-3.03, -2.07))  # off the pixel grid: no sample on the edge
        elif case == "sees-none":
            H = camera_h(d, shift=(500.0, 500.0))
        elif case == "behind-camera":
            H = camera_h(d, tilt=-0.25)
        else:
            H = camera_h(d)
        H = H.to(dtype)
    return alpha.to(dtype), values.to(dtype), H, cam


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", list(CASES))
def test_composite_matches_twin(backend, case, dtype):
    alpha, values, H, out_hw = make_case(case, dtype)
    got = composite(alpha, values, H, out_hw, backend=backend)
    want = composite(alpha, values, H, out_hw, backend="torch")
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape and a.dtype == dtype
        assert_close(a, b)
    kind = CASES[case][5]
    if kind == "zeros" or case == "sees-none":
        assert not got[0].any() and not got[1].any()
    if kind == "ones" and H is None:
        assert torch.equal(got[0], values[:, 0]) and (got[1] == 1).all()


def test_values_beyond_the_kernels_int32_reach_composite_in_channel_groups(backend, monkeypatch):
    """As the grid's: values of more elements than the kernels' int32 indices reach are composited a group of
    channels at a time, with the one call's image, opacity and gradients (the limit lowered to two channels)."""
    import nvos_kernels._validate as check

    alpha, values, H, out_hw = make_case("features-camera", torch.float64)
    values = values[:5]

    def run():
        a, v = alpha.clone().requires_grad_(), values.clone().requires_grad_()
        image, opacity = composite(a, v, H, out_hw, backend=backend)
        (image.sin().sum() + opacity.square().sum()).backward()
        return image.detach(), opacity.detach(), a.grad, v.grad

    want = run()
    monkeypatch.setattr(check, "MAX_KERNEL_ELEMENTS", 2 * alpha.numel())
    assert len(check.channel_groups("values", values)) == 3
    for a, b in zip(run(), want, strict=True):
        assert_close(a, b)


# ----------------------------------------------------------------------------------------
# (c) gradients

GRAD_CASES = [
    "rgb",
    "rgb-camera",
    "features",
    "features-camera",
    "all-opaque",
    "all-opaque-camera",
    "dense",
    "rays-leave-volume",
    "behind-camera",
    "C=0",
    "D=0",
]


def grads(backend, alpha, values, H, out_hw, g_image, g_opacity, only=None):
    a = alpha.clone().requires_grad_()
    v = values.clone().requires_grad_()
    image, opacity = composite(a, v, H, out_hw, backend=backend)
    loss = (image * g_image).sum() * (only != "opacity") + (opacity * g_opacity).sum() * (only != "image")
    loss.backward()
    return a.grad, v.grad


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", GRAD_CASES)
def test_gradients_match_twin_autograd(backend, case, dtype):
    alpha, values, H, out_hw = make_case(case, dtype)
    g = seeded(7)
    hw = out_hw or tuple(alpha.shape[1:])
    g_image = torch.randn((values.shape[0], *hw), generator=g, dtype=torch.float64).to(dtype)
    g_opacity = torch.randn(hw, generator=g, dtype=torch.float64).to(dtype)
    for only in (None, "image", "opacity"):
        got = grads(backend, alpha, values, H, out_hw, g_image, g_opacity, only)
        want = grads("torch", alpha, values, H, out_hw, g_image, g_opacity, only)
        for a, b in zip(got, want, strict=True):
            assert a.shape == b.shape and a.dtype == dtype
            assert_close(a, b)


def test_opaque_plane_gradient_sees_what_it_hides(backend):
    """dL/dα_0 = v_0 − v_1 when planes 0 and 1 are opaque: no 0/0 at α = 1."""
    a = torch.ones(3, 1, 1, dtype=torch.float64, requires_grad=True)
    v = torch.tensor([2.0, 5.0, 7.0], dtype=torch.float64).view(1, 3, 1, 1).requires_grad_()
    image, _ = composite(a, v, backend=backend)
    image.sum().backward()
    assert a.grad.flatten().tolist() == [2.0 - 5.0, 0.0, 0.0]
    assert v.grad.flatten().tolist() == [1.0, 0.0, 0.0]


@pytest.mark.parametrize("use_h", [False, True], ids=["reference-view", "other-camera"])
def test_gradcheck(backend, use_h):
    g = seeded(3)
    d = 3
    alpha = (0.05 + 0.85 * torch.rand(d, 3, 4, generator=g, dtype=torch.float64)).requires_grad_()
    values = (torch.rand(2, d, 3, 4, generator=g, dtype=torch.float64) * 2 - 1).requires_grad_()
    H, out_hw = (camera_h(d, scale=0.8, shift=(0.3, 0.2)), (3, 5)) if use_h else (None, None)

    def f(a, v):
        return composite(a, v, H, out_hw, backend=backend)

    assert torch.autograd.gradcheck(f, (alpha, values), eps=1e-6, atol=1e-8)


def test_no_grad_path_returns_plain_tensors(backend):
    alpha, values, _, _ = make_case("rgb", torch.float32)
    image, opacity = composite(alpha, values, backend=backend)
    assert not image.requires_grad and not opacity.requires_grad


# ----------------------------------------------------------------------------------------
# (d) bad inputs


@pytest.mark.parametrize(
    "call, match",
    [
        (
            lambda b: composite(torch.rand(3, 4, 5), torch.rand(2, 3, 4, 4), backend=b),
            r"values must be \(C, 3, 4, 5\) to match alpha, got \(2, 3, 4, 4\)",
        ),
        (
            lambda b: composite(torch.rand(3, 4, 5), torch.rand(3, 4, 5), backend=b),
            r"values must be \(C, D, H, W\)",
        ),
        (
            lambda b: composite(torch.rand(3, 4, 5), torch.rand(1, 3, 4, 5).double(), backend=b),
            r"must share one dtype",
        ),
        (
            lambda b: composite(
                torch.rand(3, 4, 5), torch.rand(1, 3, 4, 5), torch.eye(3).expand(3, 3, 3), backend=b
            ),
            r"out_hw \(H, W\) of the camera is required",
        ),
        (
            lambda b: composite(
                torch.rand(3, 4, 5), torch.rand(1, 3, 4, 5), torch.eye(3).expand(2, 3, 3), (4, 5), backend=b
            ),
            r"one homography per plane \(D=3\)",
        ),
    ],
)
def test_bad_inputs(backend, call, match):
    with pytest.raises(ValueError, match=match):
        call(backend)


def test_taichi_refuses_homography_gradients():
    from conftest import requires

    requires("taichi", "composite")
    H = torch.eye(3).repeat(2, 1, 1).requires_grad_()
    with pytest.raises(ValueError, match="differentiable w.r.t. alpha and values only"):
        composite(torch.rand(2, 3, 4), torch.rand(1, 2, 3, 4), H, (3, 4), backend="taichi")
