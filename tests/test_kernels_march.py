"""march family: transmittance along rays and the first voxel below γ.

(a) every backend against a plain Python loop (reference rays, and rays of another camera
through the plane homographies); (b) every backend against the torch twin on seeded random,
asymmetric, empty and degenerate inputs; (d) bad inputs give clear errors.
"""

from __future__ import annotations

import pytest
import torch
from conftest import assert_close, bilinear_at, camera_h, project, seeded

from nvos_kernels import first_surface, transmittance
from nvos_kernels._torch.march import exclusive_transmittance, sampled_alpha

pytestmark = pytest.mark.family("march")

DTYPES = (torch.float32, torch.float64)


def loop_rays(alpha, H, out_hw, gamma):
    """Per-ray Python loop: T_0 = 1, T_{d+1} = T_d (1 - a_d); first d with T_{d+1} < gamma."""
    d = alpha.shape[0]
    h, w = out_hw
    T = torch.zeros((d, h, w), dtype=torch.float64)
    first = torch.full((h, w), -1, dtype=torch.long)
    for v in range(h):
        for u in range(w):
            t = 1.0
            for k in range(d):
                if H is None:
                    a = float(alpha[k, v, u])
                else:
                    x, y, front = project(H[k], u, v)
                    a = bilinear_at(alpha[k], x, y) if front else 0.0
                T[k, v, u] = t
                t *= 1 - a
                if t < gamma and first[v, u] < 0:
                    first[v, u] = k
    return T, first


@pytest.mark.parametrize("use_h", [False, True], ids=["reference-rays", "camera-rays"])
def test_transmittance_and_first_surface_equal_python_loop(backend, use_h):
    g = seeded(0)
    alpha = torch.rand(5, 4, 7, generator=g, dtype=torch.float64) ** 2
    H, out_hw = (camera_h(5), (6, 3)) if use_h else (None, (4, 7))
    T_want, first_want = loop_rays(alpha, H, out_hw, 0.2)
    assert_close(transmittance(alpha, H, out_hw, backend=backend), T_want)
    got = first_surface(alpha, 0.2, H, out_hw, backend=backend)
    assert got.dtype == torch.int64
    assert torch.equal(got, first_want)
    assert (first_want >= 0).any() and (first_want < 0).any()


def test_golden_values(backend):
    alpha = torch.tensor([0.5, 0.5, 1.0, 0.0]).view(4, 1, 1)
    assert transmittance(alpha, backend=backend).flatten().tolist() == [1.0, 0.5, 0.25, 0.0]
    assert first_surface(alpha, 0.3, backend=backend).item() == 1  # T_2 = 0.25 < 0.3
    assert first_surface(alpha, 0.25, backend=backend).item() == 2  # strict: T_2 is not below
    assert first_surface(alpha, 1.0, backend=backend).item() == 0


# ----------------------------------------------------------------------------------------
# (b) against the torch twin

# (D, H_mpi, W_mpi, camera (H, W) or None, alpha kind)
CASES = {
    "asymmetric": (7, 5, 9, None, "random"),
    "wide": (6, 3, 37, None, "random"),  # two groups of CPU lanes and 5 columns left over
    "lanes-exact": (5, 3, 32, None, "random"),  # whole groups of CPU lanes, no column left over
    "asymmetric-camera": (6, 8, 5, (4, 11), "random"),
    "all-transparent": (4, 3, 5, None, "zeros"),
    "all-opaque": (4, 3, 5, None, "ones"),
    "all-opaque-camera": (3, 6, 6, (5, 4), "ones"),
    "rays-leave-volume": (5, 6, 7, (9, 10), "random"),
    "sees-none": (4, 5, 5, (3, 3), "random"),
    "behind-camera": (4, 6, 6, (5, 7), "random"),
    "sparse": (12, 4, 6, None, "sparse"),
    "D=0": (0, 3, 4, None, "random"),
    "H=0": (3, 0, 4, None, "random"),
    "D=0-camera": (0, 3, 4, (2, 5), "random"),
    "empty-mpi-camera": (3, 0, 4, (2, 5), "random"),
    "empty-camera": (3, 4, 4, (0, 5), "random"),
}


def make_case(case, dtype):
    d, h, w, cam, kind = CASES[case]
    g = seeded(sum(map(ord, case)))
    alpha = {
        "random": lambda: torch.rand(d, h, w, generator=g, dtype=torch.float64),
        "zeros": lambda: torch.zeros(d, h, w, dtype=torch.float64),
        "ones": lambda: torch.ones(d, h, w, dtype=torch.float64),
        "sparse": lambda: (
            torch.rand(d, h, w, generator=g, dtype=torch.float64) * (torch.rand(d, h, w, generator=g) < 0.2)
        ),
    }[kind]().to(dtype)
    if cam is None:
        return alpha, None, None
    if case == "rays-leave-volume":  # zoomed out: many rays miss the planes, some cross the edge
        H = camera_h(d, scale=1.3, shift=(-3.03, -2.07))  # off the pixel grid: no sample on the edge
    elif case == "sees-none":
        H = camera_h(d, shift=(500.0, 500.0))
    elif case == "behind-camera":
        H = camera_h(d, tilt=-0.25)  # p2 <= 0 for the right part of the image
    else:
        H = camera_h(d)
    return alpha, H.to(dtype), cam


def near_threshold(alpha, H, out_hw, gamma, eps):
    """Rays where some T_{d+1} is within eps of gamma (rounding may move the first hit)."""
    a = sampled_alpha(alpha.double(), None if H is None else H.double(), out_hw or alpha.shape[1:])
    after = exclusive_transmittance(a) * (1 - a) if a.shape[0] else a
    return ((after - gamma).abs() < eps).any(0) if a.shape[0] else torch.zeros(a.shape[1:], dtype=torch.bool)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", list(CASES))
def test_transmittance_matches_twin(backend, case, dtype):
    alpha, H, out_hw = make_case(case, dtype)
    got = transmittance(alpha, H, out_hw, backend=backend)
    want = transmittance(alpha, H, out_hw, backend="torch")
    assert got.shape == want.shape and got.dtype == dtype
    assert_close(got, want)
    if case == "sees-none" or CASES[case][4] == "zeros":
        assert (got == 1).all()


@pytest.mark.parametrize("gamma", [0.01, 0.5])
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", list(CASES))
def test_first_surface_matches_twin(backend, case, dtype, gamma):
    alpha, H, out_hw = make_case(case, dtype)
    got = first_surface(alpha, gamma, H, out_hw, backend=backend)
    want = first_surface(alpha, gamma, H, out_hw, backend="torch")
    assert got.shape == want.shape and got.dtype == torch.int64
    differ = got != want
    if differ.any():
        eps = 1e-5 if dtype == torch.float32 else 1e-12
        assert not (differ & ~near_threshold(alpha, H, out_hw, gamma, eps)).any()
    kind = CASES[case][4]
    if kind == "zeros" or case == "sees-none":
        assert (got == -1).all()
    if kind == "ones" and H is None:
        assert (got == 0).all()


# ----------------------------------------------------------------------------------------
# (d) bad inputs


@pytest.mark.parametrize(
    "call, error, match",
    [
        (
            lambda b: transmittance(torch.rand(3, 4), backend=b),
            ValueError,
            r"alpha must be \(D, H, W\), got shape \(3, 4\)",
        ),
        (
            lambda b: transmittance(torch.rand(3, 4, 5), torch.eye(3).expand(2, 3, 3), (4, 5), backend=b),
            ValueError,
            r"one homography per plane \(D=3\)",
        ),
        (
            lambda b: transmittance(torch.rand(2, 4, 5), torch.eye(3).expand(2, 3, 3), backend=b),
            ValueError,
            r"out_hw \(H, W\) of the camera is required",
        ),
        (
            lambda b: transmittance(torch.rand(2, 4, 5), out_hw=(5, 4), backend=b),
            ValueError,
            r"out_hw must be alpha's \(H, W\) \(4, 5\)",
        ),
        (
            lambda b: transmittance(
                torch.rand(2, 4, 5), torch.eye(3, dtype=torch.float64).expand(2, 3, 3), (4, 5), backend=b
            ),
            ValueError,
            r"must share one dtype",
        ),
        (
            lambda b: first_surface(torch.rand(2, 4, 5), 0.0, backend=b),
            ValueError,
            r"gamma must be in \(0, 1\]",
        ),
        (
            lambda b: first_surface(torch.rand(2, 4, 5), 1.5, backend=b),
            ValueError,
            r"gamma must be in \(0, 1\]",
        ),
        (
            lambda b: first_surface(torch.ones(2, 4, 5, dtype=torch.uint8), backend=b),
            ValueError,
            r"alpha must have dtype in",
        ),
    ],
)
def test_bad_inputs(backend, call, error, match):
    with pytest.raises(error, match=match):
        call(backend)
