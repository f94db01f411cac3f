"""grid family: ray marching through a dense world-space voxel grid, compositing, and its gradients.

(a) every backend against a per-ray Python loop, analytic cases (a box and a slab of density) and
point probes that pin the conventions; (b) against the torch twin on seeded random, asymmetric,
empty and degenerate inputs (rays that miss the box, start inside it, ``near >= far``, run along
an axis); (c) gradients against the twin's autograd, and ``torch.autograd.gradcheck`` in float64
of each backend's own backward; (d) empty-space skipping; (e) bad inputs; (f) ``grid_samples``, the
composite's sparse entries: against a per-ray loop and the twin (as sets of entries), ``min_weight``,
skipping, empty and missing rays, its bad inputs. Values are drawn in [-1, 1] so that early termination
(T < 1e-6) stays inside ``TOL``.
"""

from __future__ import annotations

import math

import pytest
import torch
from conftest import TOL, assert_close, requires, seeded

from nvos_kernels import GridOccupancy, channels_last, grid_composite, grid_march, grid_occupancy, grid_samples
from nvos_kernels._torch.grid import march_samples
from nvos_kernels._torch.march import exclusive_transmittance

pytestmark = pytest.mark.family("grid")

DTYPES = (torch.float32, torch.float64)
LO, HI = (-1.0, -0.8, -0.5), (1.2, 0.9, 0.7)


def trilinear_at(grid, lo, hi, x) -> float:
    """Independent scalar reference of the sampling convention (tests only): ``grid`` (X, Y, Z),
    voxel centres at ``lo + (i + 0.5) h``, clamped to the edge voxels in the outer half voxels,
    zero outside the closed box."""
    if not all(a <= c <= b for a, c, b in zip(lo, x, hi, strict=True)):
        return 0.0
    idx = []
    for a in range(3):
        n = grid.shape[a]
        f = min(max((x[a] - lo[a]) * n / (hi[a] - lo[a]) - 0.5, 0.0), n - 1.0)
        i0 = int(math.floor(f))
        idx.append(((i0, 1 - (f - i0)), (min(i0 + 1, n - 1), f - i0)))
    return sum(wx * wy * wz * float(grid[ix, iy, iz])
               for ix, wx in idx[0] for iy, wy in idx[1] for iz, wz in idx[2])


def loop_rays(density, values, lo, hi, origins, directions, near, far, step, gamma):
    """Per-ray Python loop over t_k = near + (k + 0.5) step < far (no box clipping, no early stop); the image
    has the depth rows Σ w t, Σ w t² after the values'."""
    n = origins.shape[0]
    out = {k: torch.zeros(n, dtype=torch.float64) for k in ("T", "opacity", "depth", "weight", "first")}
    c = values.shape[0]
    image = torch.zeros((c + 2, n), dtype=torch.float64)
    for r in range(n):
        o, d = origins[r].tolist(), directions[r].tolist()
        length = math.sqrt(sum(c * c for c in d))
        d = [c / length for c in d]
        t_left, opacity, best, depth, first = 1.0, 0.0, 0.0, math.inf, math.inf
        k = 0
        while (t := float(near[r]) + (k + 0.5) * step) < float(far[r]):
            x = [o[a] + t * d[a] for a in range(3)]
            alpha = 1 - math.exp(-trilinear_at(density, lo, hi, x) * step)
            w = t_left * alpha
            for ch in range(c):
                image[ch, r] += w * trilinear_at(values[ch], lo, hi, x)
            image[c, r] += w * t
            image[c + 1, r] += w * t * t
            opacity += w
            if w > best:
                best, depth = w, t
            t_left *= 1 - alpha
            if t_left < gamma and first == math.inf:
                first = t
            k += 1
        for key, v in zip(out, (t_left, opacity, depth, best, first), strict=True):
            out[key][r] = v
    return out, image


def make_rays(n, g, lo=LO, hi=HI, dtype=torch.float64, kind="mixed"):
    """Rays from around (and inside) the box towards points in it; a share reversed (most miss), some
    with ``near >= far``."""
    lo_t, hi_t = torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)
    size = hi_t - lo_t
    pad = 0.0 if kind == "inside" else 0.8
    origins = lo_t - pad * size + (1 + 2 * pad) * size * torch.rand(n, 3, generator=g, dtype=torch.float64)
    targets = lo_t + size * torch.rand(n, 3, generator=g, dtype=torch.float64)
    directions = targets - origins
    near = 0.3 * torch.rand(n, generator=g, dtype=torch.float64)
    far = near + 0.5 + 4 * torch.rand(n, generator=g, dtype=torch.float64)
    if kind == "mixed":
        origins[2::6] = lo_t + size * torch.rand(origins[2::6].shape, generator=g, dtype=torch.float64)  # inside
        directions[::5] *= -1  # pointing away: those outside the box miss it
        near[3::9] = far[3::9] + 0.1  # near > far
        near[4::9] = far[4::9]  # near == far
    if kind == "miss":
        directions = origins - targets
        out = (origins < lo_t) | (origins > hi_t)
        origins = torch.where(out.any(dim=1, keepdim=True), origins, origins + 3 * size)
        directions = torch.where(out.any(dim=1, keepdim=True), directions, directions.abs())
    if kind == "axis":  # direction components exactly zero: the slab test's parallel branch
        axis = torch.arange(n) % 3
        directions = torch.nn.functional.one_hot(axis, 3).to(torch.float64) * torch.where(
            torch.rand(n, 1, generator=g) < 0.5, -1.0, 1.0
        ).to(torch.float64)
        origins = origins - 2 * directions * size.max()
        far = far + 4 * float(size.max())
    return origins.to(dtype), directions.to(dtype), near.to(dtype), far.to(dtype)


# ----------------------------------------------------------------------------------------
# (a) against a per-ray loop, analytic cases and probes


@pytest.mark.parametrize("occupied", [False, True], ids=["dense", "with-occupancy"])
def test_march_and_composite_equal_python_loop(backend, occupied):
    g = seeded(0)
    density = 3 * torch.rand(6, 5, 4, generator=g, dtype=torch.float64)
    density[:3] = 0  # empty blocks of 3 voxels (the occupancy skips them)
    values = torch.rand(2, 6, 5, 4, generator=g, dtype=torch.float64) * 2 - 1
    origins, directions, near, far = make_rays(12, g)
    occupancy = grid_occupancy(density, 0.0, 2) if occupied else None
    if occupied:
        assert not occupancy.occupied.all()
    want, want_image = loop_rays(density, values, LO, HI, origins, directions, near, far, 0.1, 0.2)
    got = grid_march(density, LO, HI, origins, directions, near, far, 0.1, gamma=0.2, occupancy=occupancy,
                     backend=backend)
    for name, key in zip(got._fields, want, strict=True):
        assert_close(getattr(got, name), want[key])
    image, opacity = grid_composite(density, values, LO, HI, origins, directions, near, far, 0.1,
                                    occupancy=occupancy, backend=backend)
    assert_close(image, want_image[:2])
    assert_close(opacity, want["opacity"])
    for c in (2, 0):  # the depth rows, after the values' or alone
        image, opacity = grid_composite(density, values[:c], LO, HI, origins, directions, near, far, 0.1,
                                        occupancy=occupancy, depths=True, backend=backend)
        assert image.shape == (c + 2, 12)
        assert_close(image, torch.cat([want_image[:c], want_image[2:]]))
        assert_close(opacity, want["opacity"])
    assert (got.first_depth < math.inf).any() and (got.first_depth == math.inf).any()
    assert (got.transmittance == 1).any()  # rays that miss, or with near >= far


@pytest.mark.parametrize("dtype", DTYPES)
def test_constant_box_transmittance_and_depths(backend, dtype):
    """A box of constant σ crossed along x over L = 2: T = exp(-σ L) (L / step samples inside), the
    largest weight at the first sample inside, T below γ after ⌈ln(1/γ) / (σ step)⌉ samples."""
    sigma, step, gamma = 5.0, 0.1, 0.01
    density = torch.full((6, 5, 4), sigma, dtype=dtype)
    origins = torch.tensor([[-1.0, 0.1, 0.05], [-1.0, -1.5, 0.05]], dtype=dtype)  # the second passes below
    directions = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=dtype)
    r = grid_march(density, (0, -1, -0.5), (2, 1, 0.5), origins, directions, 0.0, 10.0, step, gamma=gamma,
                   backend=backend)
    want_T = math.exp(-sigma * 2.0)
    assert_close(r.transmittance, torch.tensor([want_T, 1.0], dtype=dtype))
    assert_close(r.opacity, torch.tensor([1 - want_T, 0.0], dtype=dtype))
    assert_close(r.max_weight_depth, torch.tensor([1.05, math.inf], dtype=dtype))
    assert_close(r.max_weight, torch.tensor([1 - math.exp(-sigma * step), 0.0], dtype=dtype))
    samples = math.ceil(math.log(1 / gamma) / (sigma * step))  # T_{k+1} = exp(-σ step (k + 1)) < γ
    assert_close(r.first_depth, torch.tensor([1.05 + (samples - 1) * step, math.inf], dtype=dtype))


@pytest.mark.parametrize("dtype", DTYPES)
def test_slab(backend, dtype):
    """A slab of voxels 10..14 (of 20 along x, 0.1 apart): σ ramps up over the voxel before and down over
    the one after (trilinear), so the optical depth through it is 0.5 σ (midpoint samples integrate each
    linear piece exactly); the weight σ(x) e^{-τ(x)} peaks on the front ramp where σ = σ' (x = 1.0 for
    σ = 40), and T falls below γ where τ(x) = ln(1/γ)."""
    sigma, step, gamma = 40.0, 0.01, 0.01
    density = torch.zeros((20, 3, 3), dtype=dtype)
    density[10:15] = sigma
    lo, hi = (0.0, 0.0, 0.0), (2.0, 0.3, 0.3)
    origins = torch.tensor([[-0.5, 0.15, 0.15]], dtype=dtype)
    directions = torch.tensor([[1.0, 0.0, 0.0]], dtype=dtype)
    faint = grid_march(density / 40, lo, hi, origins, directions, 0.0, 5.0, step, gamma=gamma, backend=backend)
    assert_close(faint.transmittance, torch.tensor([math.exp(-0.5)], dtype=dtype), rtol=1e-4, atol=0)
    assert faint.first_depth.item() == math.inf
    r = grid_march(density, lo, hi, origins, directions, 0.0, 5.0, step, gamma=gamma, backend=backend)
    assert abs(r.max_weight_depth.item() - (1.0 + 0.5)) <= step  # x = t - 0.5
    # τ(x) over the ramp 0.95..1.05 is 200 (x - 0.95)², reaching 2 at 1.05; then 40 (x - 1.05)
    x_first = 1.05 + (math.log(1 / gamma) - 2.0) / sigma
    assert abs(r.first_depth.item() - (x_first + 0.5)) <= step


def probe(density, values, lo, hi, points, dtype=torch.float64, backend=None):
    """σ and values at world ``points`` (P, 3), read back through one-sample rays: T = exp(-σ(p) step)."""
    g = seeded(11)
    directions = torch.nn.functional.normalize(torch.randn(points.shape[0], 3, generator=g, dtype=dtype), dim=1)
    step, t = 1e-3, 0.7
    origins = points - t * directions  # the ray's only sample: t_0 = near + step / 2 = t < far
    r = grid_march(density, lo, hi, origins, directions, t - step / 2, t + step / 2, step, backend=backend)
    image, opacity = grid_composite(density, values, lo, hi, origins, directions, t - step / 2, t + step / 2, step,
                                    backend=backend)
    return -torch.log(r.transmittance) / step, image / opacity


def test_convention_voxel_centres_axes_and_border(backend):
    """Voxel (i, j, k) of an asymmetric grid sits at lo + (i + 0.5, j + 0.5, k + 0.5) · (hi - lo) / (X, Y, Z);
    halfway between centres the average; the outer half voxels the edge voxel; outside the box zero."""
    X, Y, Z = 4, 3, 2
    i, j, k = torch.meshgrid(torch.arange(X), torch.arange(Y), torch.arange(Z), indexing="ij")
    density = (1.0 + i + 10 * j + 100 * k).double()  # tells the axes apart
    values = torch.stack([density * 0.01, -density]).double()
    lo, hi = (-1.0, 0.0, 2.0), (1.0, 0.6, 2.2)
    h = torch.tensor([(b - a) / n for a, b, n in zip(lo, hi, (X, Y, Z), strict=True)], dtype=torch.float64)
    centres = torch.tensor(lo, dtype=torch.float64) + (torch.stack([i, j, k], dim=-1).reshape(-1, 3) + 0.5) * h
    sigma, v = probe(density, values, lo, hi, centres, backend=backend)
    assert_close(sigma, density.reshape(-1), rtol=1e-7, atol=0)  # -log(T) / step: T rounds to 1e-16
    assert_close(v, values.reshape(2, -1), rtol=1e-7, atol=0)
    between = centres[[0, 2]].clone()
    between[:, 0] += h[0] / 2  # halfway to voxel (1, j, k)
    sigma, _ = probe(density, values, lo, hi, between, backend=backend)
    want = (density[0].reshape(-1)[[0, 2]] + density[1].reshape(-1)[[0, 2]]) / 2  # voxels (0, 0, 0), (0, 1, 0)
    assert_close(sigma, want, rtol=1e-7, atol=0)
    border = torch.tensor([[-0.99, 0.01, 2.01], [0.99, 0.59, 2.19], [0.0, 0.3, 2.199]], dtype=torch.float64)
    sigma, _ = probe(density, values, lo, hi, border, backend=backend)
    assert_close(sigma[:2], torch.tensor([density[0, 0, 0], density[-1, -1, -1]], dtype=torch.float64),
                 rtol=1e-7, atol=0)
    assert_close(sigma[2], (density[1, 1, 1] + density[2, 1, 1]) / 2, rtol=1e-7, atol=0)
    outside = torch.tensor([[-1.001, 0.3, 2.1], [0.0, 0.601, 2.1], [0.0, 0.3, 1.999]], dtype=torch.float64)
    r = probe(density, values, lo, hi, outside, backend=backend)[0]
    assert (r == 0).all()


def test_directions_need_not_be_unit(backend):
    g = seeded(5)
    density = 2 * torch.rand(5, 4, 6, generator=g, dtype=torch.float64)
    origins, directions, near, far = make_rays(20, g)
    unit = grid_march(density, LO, HI, origins, directions / directions.norm(dim=1, keepdim=True), near, far, 0.07,
                      backend=backend)
    scaled = grid_march(density, LO, HI, origins, 3.7 * directions, near, far, 0.07, backend=backend)
    for a, b in zip(scaled, unit, strict=True):
        assert_close(a, b)


# ----------------------------------------------------------------------------------------
# (b) against the torch twin

# (X, Y, Z, C, rays, ray kind, density kind, occupancy block or None)
CASES = {
    "random": (12, 10, 8, 3, 64, "mixed", "random", None),
    "random-occupancy": (12, 10, 8, 3, 64, "mixed", "blocks", 4),
    "inside": (7, 9, 5, 2, 32, "inside", "random", None),
    "miss": (6, 5, 4, 2, 24, "miss", "random", None),
    "axis-aligned": (8, 6, 7, 1, 24, "axis", "random", None),
    "dense": (6, 7, 5, 5, 32, "mixed", "dense", None),  # early termination happens
    "sparse": (10, 6, 8, 2, 48, "mixed", "sparse", 3),
    "far-inf": (6, 5, 7, 2, 24, "far-inf", "random", None),
    "one-voxel": (1, 1, 1, 2, 16, "mixed", "random", None),
    "thin": (1, 5, 3, 1, 16, "mixed", "random", 2),
    "C=0": (5, 4, 3, 0, 16, "mixed", "random", None),
    "N=0": (5, 4, 3, 2, 0, "mixed", "random", None),
    "X=0": (0, 4, 3, 2, 8, "mixed", "random", None),
}
STEP = 0.05


def make_case(case, dtype):
    x, y, z, c, n, rays, kind, block = CASES[case]
    g = seeded(sum(map(ord, case)))
    shape = (x, y, z)
    density = {
        "random": lambda: 8 * torch.rand(shape, generator=g, dtype=torch.float64),
        "dense": lambda: 20 + 30 * torch.rand(shape, generator=g, dtype=torch.float64),
        "sparse": lambda: 40 * torch.rand(shape, generator=g, dtype=torch.float64) * (
            torch.rand(shape, generator=g) < 0.1
        ),
        "blocks": lambda: 10 * torch.rand(shape, generator=g, dtype=torch.float64) * (
            torch.rand((3, 3, 2), generator=g) < 0.4
        ).repeat_interleave(4, 0).repeat_interleave(4, 1).repeat_interleave(4, 2)[:x, :y, :z],
    }[kind]()
    values = torch.rand((c, *shape), generator=g, dtype=torch.float64) * 2 - 1
    origins, directions, near, far = make_rays(n, g, kind="mixed" if rays == "far-inf" else rays)
    if rays == "far-inf":
        far = torch.full_like(far, math.inf)
    occupancy = grid_occupancy(density.to(dtype), 0.0, block) if block else None
    cast = [t.to(dtype) for t in (density, values, origins, directions, near, far)]
    return (*cast, occupancy)


def samples64(density, lo, hi, origins, directions, near, far, step, occupancy):
    """The twin's per-sample depths t, weights w and T_{k+1} in float64 (for the near-ties below)."""
    d = directions.double()
    d = d / d.norm(dim=1, keepdim=True)
    t, alpha, *_ = march_samples(density.double(), lo, hi, origins.double(), d, near.double(), far.double(), step,
                                 occupancy)
    T = exclusive_transmittance(alpha.T).T
    return t, T * alpha, T * (1 - alpha)


def near_tie(samples, got, want, which, gamma, eps):
    """Rays where ``got`` and ``want`` depths differ only by rounding: the two candidate samples' weights
    (``which="weight"``) or their T_{k+1} against gamma (``"first"``) lie within ``eps``."""
    t, w, after = samples
    out = torch.zeros(got.shape, dtype=torch.bool)
    for r in torch.nonzero(got != want).flatten().tolist():
        ks = [int((t[r] - float(d)).abs().argmin()) for d in (got[r], want[r]) if math.isfinite(float(d))]
        if which == "weight":
            out[r] = len(ks) == 2 and abs(float(w[r, ks[0]] - w[r, ks[1]])) < eps
        else:
            out[r] = any(abs(float(after[r, k]) - gamma) < eps for k in ks)
    return out


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", list(CASES))
def test_grid_march_matches_twin(backend, case, dtype):
    density, _, origins, directions, near, far, occupancy = make_case(case, dtype)
    gamma = 0.01
    got = grid_march(density, LO, HI, origins, directions, near, far, STEP, gamma=gamma, occupancy=occupancy,
                     backend=backend)
    want = grid_march(density, LO, HI, origins, directions, near, far, STEP, gamma=gamma, occupancy=occupancy,
                      backend="torch")
    eps = 1e-5 if dtype == torch.float32 else 1e-12
    for name, a, b in zip(got._fields, got, want, strict=True):
        assert a.shape == b.shape == (origins.shape[0],) and a.dtype == dtype, name
        if name in ("max_weight_depth", "first_depth") and not torch.equal(a, b):
            samples = samples64(density, LO, HI, origins, directions, near, far, STEP, occupancy)
            tie = near_tie(samples, a, b, "weight" if name == "max_weight_depth" else "first", gamma, eps)
            a, b = a[~tie], b[~tie]
        assert_close(a, b)
    hit = want.opacity > 0
    if case in ("miss", "X=0"):
        assert not hit.any() and (got.transmittance == 1).all() and (got.first_depth == math.inf).all()
    if case in ("random", "inside", "dense", "axis-aligned"):
        assert hit.any() and (got.first_depth < math.inf).any()
    assert (got.max_weight_depth[~hit] == math.inf).all() and (got.max_weight[~hit] == 0).all()


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", list(CASES))
def test_grid_composite_matches_twin(backend, case, dtype):
    density, values, origins, directions, near, far, occupancy = make_case(case, dtype)
    got = grid_composite(density, values, LO, HI, origins, directions, near, far, STEP, occupancy=occupancy,
                         backend=backend)
    want = grid_composite(density, values, LO, HI, origins, directions, near, far, STEP, occupancy=occupancy,
                          backend="torch")
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape and a.dtype == dtype
        assert_close(a, b)
    assert got[0].shape == (values.shape[0], origins.shape[0])


def test_rays_that_miss_or_have_no_samples_see_nothing(backend):
    density, values, origins, directions, near, far, _ = make_case("random", torch.float64)
    r = grid_march(density, LO, HI, origins, directions, near, far, STEP, backend=backend)
    empty = near >= far
    assert empty.sum() >= 10
    assert (r.transmittance[empty] == 1).all() and (r.opacity[empty] == 0).all()
    inside = ((origins > torch.tensor(LO)) & (origins < torch.tensor(HI))).all(dim=1) & ~empty
    assert (r.opacity[inside] > 0).sum() >= 8  # rays starting inside the box


# ----------------------------------------------------------------------------------------
# (c) gradients

GRAD_CASES = ["random", "random-occupancy", "inside", "dense", "axis-aligned", "one-voxel", "C=0"]


def grads(backend, density, values, origins, directions, near, far, occupancy, g_image, g_opacity, only=None):
    d = density.clone().requires_grad_()
    v = values.clone().requires_grad_()
    image, opacity = grid_composite(d, v, LO, HI, origins, directions, near, far, STEP, occupancy=occupancy,
                                    backend=backend)
    loss = (image * g_image).sum() * (only != "opacity") + (opacity * g_opacity).sum() * (only != "image")
    loss.backward()
    return d.grad, v.grad


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", GRAD_CASES)
def test_gradients_match_twin_autograd(backend, case, dtype):
    density, values, origins, directions, near, far, occupancy = make_case(case, dtype)
    g = seeded(7)
    g_image = torch.randn((values.shape[0], origins.shape[0]), generator=g, dtype=torch.float64).to(dtype)
    g_opacity = torch.randn(origins.shape[0], generator=g, dtype=torch.float64).to(dtype)
    for only in (None, "image", "opacity"):
        got = grads(backend, density, values, origins, directions, near, far, occupancy, g_image, g_opacity, only)
        want = grads("torch", density, values, origins, directions, near, far, occupancy, g_image, g_opacity, only)
        for a, b in zip(got, want, strict=True):
            assert a.shape == b.shape and a.dtype == dtype
            assert_close(a, b)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", ["random", "random-occupancy", "inside", "axis-aligned"])
def test_channels_last_values_composite_and_differentiate_alike(backend, case, dtype):
    """Values stored channels last give the contiguous values' image, opacity and gradients, the values'
    gradient in their layout."""
    density, values, origins, directions, near, far, occupancy = make_case(case, dtype)
    values = torch.cat([values, values.flip(0) * 0.5, -values])  # several channels
    last = channels_last(values)
    assert last.stride()[0] == 1 and torch.equal(last, values) and channels_last(last) is last
    g = seeded(7)
    g_image = torch.randn((values.shape[0], origins.shape[0]), generator=g, dtype=torch.float64).to(dtype)
    g_opacity = torch.randn(origins.shape[0], generator=g, dtype=torch.float64).to(dtype)
    want = grid_composite(density, values, LO, HI, origins, directions, near, far, STEP, occupancy=occupancy,
                          backend=backend)
    got = grid_composite(density, last, LO, HI, origins, directions, near, far, STEP, occupancy=occupancy,
                         backend=backend)
    want_grads = grads(backend, density, values, origins, directions, near, far, occupancy, g_image, g_opacity)
    got_grads = grads(backend, density, last, origins, directions, near, far, occupancy, g_image, g_opacity)
    assert got_grads[1].stride() == last.stride()
    for a, b in zip((*got, *got_grads), (*want, *want_grads), strict=True):
        assert_close(a, b)


def test_channels_last_leaves_one_channel_and_refuses_other_shapes():
    one = torch.rand(1, 2, 3, 4)
    assert channels_last(one) is one
    with pytest.raises(ValueError, match=r"values must be \(C, X, Y, Z\)"):
        channels_last(torch.rand(2, 3, 4))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", ["random", "random-occupancy", "inside", "C=0"])
def test_depth_rows_gradients_match_twin_autograd(backend, case, dtype):
    """The depth rows' gradients (w.r.t. the density: nothing is read for them) with the values' beside them."""
    density, values, origins, directions, near, far, occupancy = make_case(case, dtype)
    g = seeded(9)
    g_image = torch.randn((values.shape[0] + 2, origins.shape[0]), generator=g, dtype=torch.float64).to(dtype)
    g_opacity = torch.randn(origins.shape[0], generator=g, dtype=torch.float64).to(dtype)

    def grads_with_depths(b):
        d, v = density.clone().requires_grad_(), values.clone().requires_grad_()
        image, opacity = grid_composite(d, v, LO, HI, origins, directions, near, far, STEP, occupancy=occupancy,
                                        depths=True, backend=b)
        ((image * g_image).sum() + (opacity * g_opacity).sum()).backward()
        return image, d.grad, v.grad

    for a, b in zip(grads_with_depths(backend), grads_with_depths("torch"), strict=True):
        assert a.shape == b.shape
        assert_close(a, b)


@pytest.mark.parametrize("occupied", [False, True], ids=["dense", "with-occupancy"])
def test_gradcheck_with_depth_rows(backend, occupied):
    g = seeded(4)
    density = 2 * torch.rand(4, 3, 5, generator=g, dtype=torch.float64)
    density[:, :, :2] = 0
    values = channels_last(torch.rand(2, 4, 3, 5, generator=g, dtype=torch.float64) * 2 - 1)
    origins, directions, near, far = make_rays(6, g, kind="inside")
    occupancy = grid_occupancy(density, 0.0, 2) if occupied else None

    def f(d, v):
        return grid_composite(d, v, LO, HI, origins, directions, near, far, 0.15, occupancy=occupancy, depths=True,
                              backend=backend)

    assert torch.autograd.gradcheck(f, (density.requires_grad_(), values.requires_grad_()), eps=1e-6, atol=1e-8)


@pytest.mark.parametrize("layout", ["contiguous", "channels-last"])
@pytest.mark.parametrize("occupied", [False, True], ids=["dense", "with-occupancy"])
def test_gradcheck(backend, occupied, layout):
    g = seeded(3)
    density = 2 * torch.rand(4, 3, 5, generator=g, dtype=torch.float64)
    density[:, :, :2] = 0  # an empty block along z
    values = torch.rand(2, 4, 3, 5, generator=g, dtype=torch.float64) * 2 - 1
    if layout == "channels-last":
        values = channels_last(values)
    origins, directions, near, far = make_rays(6, g, kind="inside")
    occupancy = grid_occupancy(density, 0.0, 2) if occupied else None

    def f(d, v):
        return grid_composite(d, v, LO, HI, origins, directions, near, far, 0.15, occupancy=occupancy,
                              backend=backend)

    assert torch.autograd.gradcheck(f, (density.requires_grad_(), values.requires_grad_()), eps=1e-6, atol=1e-8)


def test_values_beyond_the_kernels_int32_reach_composite_in_channel_groups(backend, monkeypatch):
    """Kernels index arrays by int32: values of more elements are composited a group of channels at a time, with
    the one call's image, opacity and gradients (the limit lowered to two channels' worth)."""
    import nvos_kernels._validate as check

    density, values, origins, directions, near, far, occupancy = make_case("random", torch.float64)
    values = torch.cat([values] * 3)[:5]  # 5 channels: groups of 2, 2 and 1
    g_image = torch.randn((5, origins.shape[0]), generator=seeded(7), dtype=torch.float64)
    g_opacity = torch.randn(origins.shape[0], generator=seeded(8), dtype=torch.float64)
    want = grid_composite(density, values, LO, HI, origins, directions, near, far, STEP, occupancy=occupancy,
                          backend=backend)
    want_grads = grads(backend, density, values, origins, directions, near, far, occupancy, g_image, g_opacity)
    monkeypatch.setattr(check, "MAX_KERNEL_ELEMENTS", 2 * density.numel() + 1)
    assert check.channel_groups("values", values) == [slice(0, 2), slice(2, 4), slice(4, 6)]
    got = grid_composite(density, values, LO, HI, origins, directions, near, far, STEP, occupancy=occupancy,
                         backend=backend)
    got_grads = grads(backend, density, values, origins, directions, near, far, occupancy, g_image, g_opacity)
    for a, b in zip((*got, *got_grads), (*want, *want_grads), strict=True):
        assert a.shape == b.shape
        assert_close(a, b)
    with_depths = grid_composite(density, values, LO, HI, origins, directions, near, far, STEP,
                                 occupancy=occupancy, depths=True, backend=backend)
    assert_close(with_depths[0][:5], want[0])  # the groups' rows, then the depth rows once
    assert_close(with_depths[0][5:], grid_composite(density, values[:0], LO, HI, origins, directions, near, far,
                                                    STEP, occupancy=occupancy, depths=True, backend=backend)[0])
    monkeypatch.setattr(check, "MAX_KERNEL_ELEMENTS", density.numel() - 1)  # not even one channel fits
    with pytest.raises(ValueError, match="one channel holds .* int32"):
        grid_composite(density, values, LO, HI, origins, directions, near, far, STEP, backend=backend)


def test_no_grad_path_returns_plain_tensors(backend):
    density, values, origins, directions, near, far, _ = make_case("random", torch.float32)
    image, opacity = grid_composite(density, values, LO, HI, origins, directions, near, far, STEP, backend=backend)
    assert not image.requires_grad and not opacity.requires_grad


@pytest.mark.parametrize("name", ["taichi", "warp"])
def test_fast_backends_refuse_ray_gradients(name):
    requires(name, "grid")
    density, values, origins, directions, near, far, _ = make_case("random", torch.float32)
    with pytest.raises(ValueError, match="differentiable w.r.t. density and values only; origins requires grad"):
        grid_composite(density.requires_grad_(), values, LO, HI, origins.requires_grad_(), directions, near, far,
                       STEP, backend=name)


# ----------------------------------------------------------------------------------------
# (d) empty-space skipping


def test_occupancy_blocks_include_the_next_voxel():
    """Block b holds voxels [b·block, (b + 1)·block]: a voxel on a block's first plane also marks the block
    before it (that block's samples interpolate towards it)."""
    density = torch.zeros(10, 4, 4)
    density[4, 1, 1] = 0.5  # first voxel of block 1 along x (block 4)
    occ = grid_occupancy(density, 0.0, 4)
    assert occ.occupied.shape == (3, 1, 1) and occ.block == 4
    assert occ.occupied.flatten().tolist() == [True, True, False]
    assert not grid_occupancy(density, 0.5, 4).occupied.any()  # strictly above the threshold
    density[9, 3, 3] = 1.0  # the last voxel: a partial block
    assert grid_occupancy(density, 0.7, 4).occupied.flatten().tolist() == [False, False, True]


def blocky(dtype, g):
    """A grid of 16×12×8 with occupied 4³ blocks and, elsewhere, a faint background below 0.05."""
    keep = (torch.rand((4, 3, 2), generator=g) < 0.2).repeat_interleave(4, 0).repeat_interleave(4, 1)
    keep = keep.repeat_interleave(4, 2)
    dense = 3 * torch.rand((16, 12, 8), generator=g, dtype=torch.float64) * keep
    background = 0.05 * torch.rand((16, 12, 8), generator=g, dtype=torch.float64)
    return dense.to(dtype), background.to(dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_skipping_with_threshold_zero_changes_nothing(backend, dtype):
    g = seeded(21)
    density, _ = blocky(dtype, g)
    values = (torch.rand((3, 16, 12, 8), generator=g, dtype=torch.float64) * 2 - 1).to(dtype)
    origins, directions, near, far = (t.to(dtype) for t in make_rays(64, g))
    occupancy = grid_occupancy(density, 0.0, 2)
    assert 0.2 < occupancy.occupied.float().mean() < 0.8
    args = (LO, HI, origins, directions, near, far, STEP)
    for a, b in zip(grid_march(density, *args, occupancy=occupancy, backend=backend),
                    grid_march(density, *args, backend=backend), strict=True):
        assert torch.equal(a, b)  # skipped samples have α = 0 exactly
    skipped = grid_composite(density, values, *args, occupancy=occupancy, backend=backend)
    for a, b in zip(skipped, grid_composite(density, values, *args, backend=backend), strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("dtype", DTYPES)
def test_skipping_with_threshold_is_bounded(backend, dtype):
    """Skipping blocks whose density is at most the threshold changes a ray's T by at most 1 − e^{−τ} and its
    composite by at most 2 max|v| (1 − e^{−τ}), τ = threshold · step · (samples inside the box)."""
    g = seeded(22)
    dense, background = blocky(dtype, g)
    density = dense + background
    threshold = 0.05
    values = (torch.rand((3, 16, 12, 8), generator=g, dtype=torch.float64) * 2 - 1).to(dtype)
    origins, directions, near, far = (t.to(dtype) for t in make_rays(64, g))
    occupancy = grid_occupancy(density, threshold, 2)
    assert not occupancy.occupied.all()
    args = (LO, HI, origins, directions, near, far, STEP)
    skip = grid_march(density, *args, occupancy=occupancy, backend=backend)
    full = grid_march(density, *args, backend=backend)
    inside = grid_march(torch.ones_like(density), *args, backend="torch").opacity  # 1 - e^{-(step · samples)}
    samples = -torch.log1p(-inside.double().clamp(max=1 - 1e-12)) / STEP
    bound = 1 - torch.exp(-threshold * STEP * samples) + 1e-6
    assert (skip.transmittance.double() - full.transmittance.double() >= -1e-6).all()  # less density, more light
    assert ((skip.transmittance.double() - full.transmittance.double()) <= bound).all()
    assert (skip.transmittance != full.transmittance).any()
    image_skip, _ = grid_composite(density, values, *args, occupancy=occupancy, backend=backend)
    image_full, _ = grid_composite(density, values, *args, backend=backend)
    assert ((image_skip - image_full).double().abs() <= 2 * bound).all()


# ----------------------------------------------------------------------------------------
# (e) empty inputs and bad inputs


def test_empty_inputs(backend):
    density = torch.rand(4, 3, 2)
    none = torch.zeros((0, 3))
    r = grid_march(density, LO, HI, none, none, 0.0, 1.0, 0.1, backend=backend)
    assert all(x.shape == (0,) for x in r)
    image, opacity = grid_composite(density, torch.rand(2, 4, 3, 2), LO, HI, none, none, 0.0, 1.0, 0.1,
                                    backend=backend)
    assert image.shape == (2, 0) and opacity.shape == (0,)
    with pytest.raises(ValueError, match="backend must be one of"):
        grid_march(density, LO, HI, none, none, 0.0, 1.0, 0.1, backend="tachi")


def _call(**over):
    args = dict(
        density=torch.rand(4, 3, 2), lo=LO, hi=HI, origins=torch.zeros(5, 3), directions=torch.ones(5, 3), near=0.0,
        far=2.0, step=0.1,
    )
    args.update(over)
    return args


@pytest.mark.parametrize(
    "over, error, match",
    [
        (dict(density=torch.rand(4, 3)), ValueError, r"density must be \(X, Y, Z\), got shape \(4, 3\)"),
        (dict(density=torch.ones(4, 3, 2, dtype=torch.int32)), ValueError, r"density must have dtype in"),
        (dict(origins=torch.zeros(5, 2)), ValueError, r"origins must be \(N, 3\), got shape \(5, 2\)"),
        (dict(directions=torch.ones(4, 3)), ValueError, r"directions must be \(N, 3\) like origins \(5, 3\)"),
        (dict(directions=torch.zeros(5, 3)), ValueError, r"directions must be finite and non-zero"),
        (dict(origins=torch.zeros(5, 3).double()), ValueError, r"must share one dtype"),
        (dict(near=torch.zeros(4)), ValueError, r"near must be \(N,\) with N=5 \(one per ray\) or a scalar"),
        (dict(far=torch.zeros(5, 1)), ValueError, r"far must be \(N,\) or a scalar, got shape \(5, 1\)"),
        (dict(near=float("nan")), ValueError, r"near must be finite"),
        (dict(far=float("nan")), ValueError, r"far must not be NaN"),
        (dict(near="0"), TypeError, r"near must be a number or a torch.Tensor"),
        (dict(lo=(0.0, 0.0)), ValueError, r"lo must be 3 finite world coordinates"),
        (dict(hi="abc"), ValueError, r"hi must be 3 world coordinates \(x, y, z\)"),
        (dict(hi=(1.2, -0.8, 0.7)), ValueError, r"hi must exceed lo on every axis"),
        (dict(step=0.0), ValueError, r"step must be a positive number"),
        (dict(step=float("inf")), ValueError, r"step must be a positive number"),
        (dict(occupancy=torch.ones(1, 1, 1, dtype=torch.bool)), TypeError, r"occupancy must be a GridOccupancy"),
        (
            dict(occupancy=GridOccupancy(torch.ones(2, 2, 2, dtype=torch.bool), 2, 0.0)),
            ValueError,
            r"occupancy.occupied must be bool \(2, 2, 1\) \(density \(4, 3, 2\) in blocks of 2\), got \(2, 2, 2\)",
        ),
    ],
)
def test_bad_inputs(backend, over, error, match):
    args = _call(**over)
    occupancy = args.pop("occupancy", None)
    with pytest.raises(error, match=match):
        grid_march(*args.values(), occupancy=occupancy, backend=backend)
    with pytest.raises(error, match=match):
        grid_samples(*args.values(), occupancy=occupancy, backend=backend)
    with pytest.raises(error, match=match):
        grid_composite(args["density"], torch.rand(1, 4, 3, 2), *list(args.values())[1:], occupancy=occupancy,
                       backend=backend)


def test_bad_values_gamma_and_occupancy_arguments(backend):
    args = list(_call().values())
    with pytest.raises(ValueError, match=r"values must be \(C, 4, 3, 2\) to match density, got \(1, 4, 3, 3\)"):
        grid_composite(args[0], torch.rand(1, 4, 3, 3), *args[1:], backend=backend)
    with pytest.raises(ValueError, match=r"values must be \(C, X, Y, Z\)"):
        grid_composite(args[0], torch.rand(4, 3, 2), *args[1:], backend=backend)
    with pytest.raises(ValueError, match=r"depths must be True or False, got 1"):
        grid_composite(args[0], torch.rand(1, 4, 3, 2), *args[1:], depths=1, backend=backend)
    with pytest.raises(ValueError, match=r"gamma must be in \(0, 1\]"):
        grid_march(*args, gamma=0.0, backend=backend)
    with pytest.raises(ValueError, match=r"threshold must be a non-negative number"):
        grid_occupancy(args[0], -1.0)
    with pytest.raises(ValueError, match=r"block must be an int >= 1"):
        grid_occupancy(args[0], 0.0, 0)


# ----------------------------------------------------------------------------------------
# (f) grid_samples: the composite's entries


def loop_entries(density, lo, hi, origins, directions, near, far, step, min_weight):
    """Per-ray Python loop (no box clipping, no early stop): ``{(ray, voxel, k): (weight, t_k)}`` of every
    sample's tap with ``T_k α_k b > min_weight``."""
    shape = density.shape
    out = {}
    for r in range(origins.shape[0]):
        o, d = origins[r].tolist(), directions[r].tolist()
        length = math.sqrt(sum(c * c for c in d))
        d = [c / length for c in d]
        t_left, k = 1.0, 0
        while (t := float(near[r]) + (k + 0.5) * step) < float(far[r]):
            x = [o[a] + t * d[a] for a in range(3)]
            alpha = 1 - math.exp(-trilinear_at(density, lo, hi, x) * step)
            w = t_left * alpha
            if all(a <= c <= b for a, c, b in zip(lo, x, hi, strict=True)):
                axes = []
                for a in range(3):
                    f = min(max((x[a] - lo[a]) * shape[a] / (hi[a] - lo[a]) - 0.5, 0.0), shape[a] - 1.0)
                    i0 = int(math.floor(f))
                    axes.append(((i0, 1 - (f - i0)), (min(i0 + 1, shape[a] - 1), f - i0)))
                for ix, wx in axes[0]:
                    for iy, wy in axes[1]:
                        for iz, wz in axes[2]:
                            if w * wx * wy * wz > min_weight:
                                out[(r, (ix * shape[1] + iy) * shape[2] + iz, k)] = (w * wx * wy * wz, t)
            t_left *= 1 - alpha
            k += 1
    return out


def sorted_entries(entries):
    """Entries sorted by (ray, depth, voxel): a canonical order whatever order a backend wrote."""
    ray, voxel, weight, depth = entries
    order = torch.argsort(voxel, stable=True)
    order = order[torch.argsort(depth[order], stable=True)]
    order = order[torch.argsort(ray[order], stable=True)]
    return ray[order], voxel[order], weight[order], depth[order]


def assert_same_entries(got, want, min_weight):
    """``got`` and ``want`` hold the same entries (ray, voxel exactly; weight, depth within ``TOL``), but for
    entries whose weight lies within rounding of ``min_weight`` (kept by one side only)."""
    got, want = sorted_entries(got), sorted_entries(want)
    if got[0].shape != want[0].shape or not (torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])):
        tol = TOL[want[2].dtype]["rtol"] * max(min_weight, 1e-30) + 1e-3 * TOL[want[2].dtype]["atol"]
        got, want = ([x[(e[2] - min_weight).abs() > tol] for x in e] for e in (got, want))
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]), "entries differ"
    assert_close(got[2], want[2])
    assert_close(got[3], want[3])


def test_samples_equal_python_loop(backend):
    g = seeded(30)
    density = 3 * torch.rand(6, 5, 4, generator=g, dtype=torch.float64)
    density[:, :2] = 0  # a sample in the empty part reads nothing
    origins, directions, near, far = make_rays(12, g)
    for min_weight in (0.0, 1e-3):
        want = loop_entries(density, LO, HI, origins, directions, near, far, 0.1, min_weight)
        ray, voxel, weight, depth = grid_samples(density, LO, HI, origins, directions, near, far, 0.1,
                                                 min_weight=min_weight, backend=backend)
        assert len(ray) == len(want) > 50
        k = torch.round((depth - near[ray]) / 0.1 - 0.5).long()
        got = {(r, v, kk): (w, t) for r, v, kk, w, t in zip(ray.tolist(), voxel.tolist(), k.tolist(),
                                                            weight.tolist(), depth.tolist(), strict=True)}
        assert got.keys() == want.keys()
        keys = sorted(want)
        assert_close(torch.tensor([got[e] for e in keys]), torch.tensor([want[e] for e in keys]))


def test_samples_constant_box(backend):
    """Along x through a box of constant σ over voxel centres: one tap per sample (frac 0), weights
    ``e^{-σ step k} (1 − e^{-σ step})``, depths ``near + (k + 0.5) step`` of the samples inside."""
    sigma, step = 2.0, 0.5
    density = torch.full((4, 1, 1), sigma, dtype=torch.float64)
    origins = torch.tensor([[-1.0, 0.5, 0.5]], dtype=torch.float64)
    directions = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    ray, voxel, weight, depth = grid_samples(density, (0, 0, 0), (2, 1, 1), origins, directions, 0.0, 10.0, step,
                                             backend=backend)
    k = torch.arange(4, dtype=torch.float64)
    assert ray.tolist() == [0] * 4 and voxel.tolist() == [0, 1, 2, 3]
    assert_close(weight, torch.exp(-sigma * step * k) * (1 - math.exp(-sigma * step)))
    assert_close(depth, 1.25 + step * k)
    assert ray.dtype == voxel.dtype == torch.int64 and weight.dtype == depth.dtype == torch.float64


@pytest.mark.parametrize("min_weight", [0.0, 1e-5, 0.02])
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", list(CASES))
def test_grid_samples_match_twin(backend, case, dtype, min_weight):
    density, _, origins, directions, near, far, occupancy = make_case(case, dtype)
    args = (density, LO, HI, origins, directions, near, far, STEP)
    got = grid_samples(*args, min_weight=min_weight, occupancy=occupancy, backend=backend)
    want = grid_samples(*args, min_weight=min_weight, occupancy=occupancy, backend="torch")
    for a, b in zip(got, want, strict=True):
        assert a.ndim == 1 and a.dtype == b.dtype and a.device == b.device
    assert got[0].dtype == got[1].dtype == torch.int64 and got[2].dtype == got[3].dtype == dtype
    assert_same_entries(got, want, min_weight)
    ray, voxel, weight, depth = got
    assert (weight > min_weight).all()
    # the documented order: ray-major, each ray's samples front to back
    same = ray[1:] == ray[:-1]
    assert (ray[1:] >= ray[:-1]).all() and (depth[1:][same] >= depth[:-1][same]).all()
    if case in ("miss", "N=0", "X=0"):
        assert len(ray) == 0
    if case in ("random", "random-occupancy", "dense", "inside", "axis-aligned"):
        assert len(ray) > 50
    if len(ray):
        assert 0 <= int(voxel.min()) and int(voxel.max()) < density.numel()
        assert int(ray.max()) < origins.shape[0]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", ["random", "random-occupancy", "inside", "dense", "thin"])
def test_samples_sum_to_the_composite(backend, case, dtype):
    """With ``min_weight = 0`` the entries are the composite, written out: ``Σ weight · values[voxel]`` per ray is
    ``grid_composite``'s image and ``Σ weight`` its opacity; raising ``min_weight`` keeps exactly the entries
    above it."""
    density, values, origins, directions, near, far, occupancy = make_case(case, dtype)
    args = (density, LO, HI, origins, directions, near, far, STEP)
    ray, voxel, weight, depth = grid_samples(*args, min_weight=0.0, occupancy=occupancy, backend=backend)
    image, opacity = grid_composite(density, values, *args[1:], occupancy=occupancy, backend="torch")
    n = origins.shape[0]
    got = torch.zeros_like(image).index_add_(1, ray, values.reshape(values.shape[0], -1)[:, voxel] * weight)
    assert_close(got, image)
    assert_close(torch.zeros_like(opacity).index_add_(0, ray, weight), opacity)
    assert len(ray) > 0 and n > 0
    high = sorted_entries(grid_samples(*args, min_weight=0.01, occupancy=occupancy, backend=backend))
    kept = sorted_entries([x[weight > 0.01] for x in (ray, voxel, weight, depth)])
    assert 0 < len(high[0]) < len(ray)
    assert all(torch.equal(a, b) for a, b in zip(high, kept, strict=True))


@pytest.mark.parametrize("dtype", DTYPES)
def test_samples_skipping_with_threshold_zero_changes_nothing(backend, dtype):
    g = seeded(23)
    density, _ = blocky(dtype, g)
    origins, directions, near, far = (t.to(dtype) for t in make_rays(64, g))
    occupancy = grid_occupancy(density, 0.0, 2)
    assert 0.2 < occupancy.occupied.float().mean() < 0.8
    args = (density, LO, HI, origins, directions, near, far, STEP)
    skipped = grid_samples(*args, occupancy=occupancy, backend=backend)
    full = grid_samples(*args, backend=backend)
    assert len(full[0]) > 100
    for a, b in zip(skipped, full, strict=True):
        assert torch.equal(a, b)  # skipped samples have α = 0 exactly: same entries, same order
    thresholded = grid_occupancy(density + 0.01, 0.05, 2)  # the faint background skipped
    fewer = grid_samples(density + 0.01, *args[1:], occupancy=thresholded, backend=backend)
    assert_same_entries(fewer, grid_samples(density + 0.01, *args[1:], occupancy=thresholded, backend="torch"), 1e-5)
    assert len(fewer[0]) < len(grid_samples(density + 0.01, *args[1:], backend=backend)[0])


def test_samples_of_empty_and_missing_rays(backend):
    density, _, origins, directions, near, far, _ = make_case("random", torch.float32)
    ray, *_ = grid_samples(density, LO, HI, origins, directions, near, far, STEP, backend=backend)
    empty = near >= far
    assert empty.sum() >= 10 and not torch.isin(ray, torch.nonzero(empty).flatten()).any()
    assert torch.isin(torch.nonzero(~empty).flatten(), ray).any()
    miss = make_case("miss", torch.float32)
    out = grid_samples(miss[0], LO, HI, *miss[2:6], STEP, backend=backend)
    assert [tuple(x.shape) for x in out] == [(0,)] * 4  # rays, but no entry at all
    assert [x.dtype for x in out] == [torch.int64, torch.int64, torch.float32, torch.float32]
    none = torch.zeros((0, 3))
    out = grid_samples(density, LO, HI, none, none, 0.0, 1.0, 0.1, backend=backend)
    assert [tuple(x.shape) for x in out] == [(0,)] * 4
    assert [x.dtype for x in out] == [torch.int64, torch.int64, torch.float32, torch.float32]
    out = grid_samples(torch.zeros(0, 3, 2), LO, HI, origins, directions, near, far, STEP, backend=backend)
    assert [tuple(x.shape) for x in out] == [(0,)] * 4


@pytest.mark.parametrize("min_weight", [-1e-3, float("nan"), float("inf"), "0", True, None])
def test_samples_bad_min_weight(backend, min_weight):
    args = list(_call().values())
    with pytest.raises(ValueError, match=r"min_weight must be a finite number >= 0, got"):
        grid_samples(*args, min_weight=min_weight, backend=backend)


def test_counted_entries_leave_no_garbage_when_the_writing_pass_keeps_fewer():
    """The two passes of grid_samples are compiled apart (Taichi) and may round a weight at ``min_weight`` the
    other way: slots the writing pass leaves are weight-0 entries with in-range indices, never stale memory."""
    from nvos_kernels._torch.grid import counted_entries

    density = torch.zeros(1, 2, 2, 2)

    def run(write, counts, offsets, ray, voxel, weight, depth):
        if not write:
            counts.copy_(torch.tensor([2, 3], dtype=torch.int32))
            return
        for n in range(2):  # one entry a ray instead of the 2 and 3 counted
            at = int(offsets[n])
            ray[at], voxel[at], weight[at], depth[at] = n, 5, 0.5, 1.0

    ray, voxel, weight, depth = counted_entries(density, 2, run)
    assert ray.tolist() == [0, 0, 1, 0, 0] and voxel.tolist() == [5, 0, 5, 0, 0]
    assert weight.tolist() == [0.5, 0.0, 0.5, 0.0, 0.0] and depth.tolist() == [1.0, 0.0, 1.0, 0.0, 0.0]


# ----------------------------------------------------------------------------- total_variation_grad


def tv_reference(x: torch.Tensor, weight: float) -> torch.Tensor:
    """``weight · TV(x)``'s gradient by autograd through the fit's own prior (Huber, ``n²``-scaled means)."""
    from nvos.fit_grid import total_variation

    leaf = x.detach().clone().requires_grad_()
    (weight * total_variation(leaf)).backward()
    return leaf.grad


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape, last", [((7, 1, 9), False), ((3, 6, 5, 7), False), ((3, 6, 5, 7), True),
                                         ((1, 4, 5, 6), False), ((2, 2, 1, 3), True)])
def test_total_variation_grad_is_the_priors_gradient_added(backend, dtype, shape, last):
    """Added to what the gradient held, in the values' own layout, with large differences clamped (Huber)."""
    from nvos_kernels import total_variation_grad

    x = torch.randn(shape, generator=seeded(3), dtype=dtype) * 2
    grad = torch.randn(shape, generator=seeded(4), dtype=dtype)
    if last:
        x, grad = channels_last(x), channels_last(grad)
    want = grad + tv_reference(x, 0.3)
    total_variation_grad(x, grad, 0.3, backend=backend)
    assert grad.stride() == x.stride()
    assert_close(grad, want)


def test_total_variation_grad_in_slabs_beyond_the_int32_reach(backend, monkeypatch):
    """Grids of more elements than the kernels index go in slabs of the outermost axis, each read with the rows
    beside it: the same gradient (the limit lowered to a few rows' worth)."""
    import nvos_kernels._validate as check
    from nvos_kernels import total_variation_grad

    for x in (torch.randn(9, 4, 5, generator=seeded(5)), channels_last(torch.randn(3, 9, 4, 5, generator=seeded(6)))):
        want = torch.zeros_like(x)
        total_variation_grad(x, want, 0.5, backend=backend)
        row = x[0].numel() if x.ndim == 3 else x.shape[0] * x.shape[2] * x.shape[3]
        monkeypatch.setattr(check, "MAX_KERNEL_ELEMENTS", 4 * row)  # slabs of 2 rows and their halos
        got = torch.zeros_like(x)
        total_variation_grad(x, got, 0.5, backend=backend)
        monkeypatch.undo()
        assert_close(got, want)
    monkeypatch.setattr(check, "MAX_KERNEL_ELEMENTS", 2 * 20)
    with pytest.raises(ValueError, match="int32"):
        total_variation_grad(x[0].contiguous(), torch.zeros_like(x[0].contiguous()), 0.5, backend=backend)


def test_total_variation_grad_bad_inputs_and_nothing_to_do():
    from nvos_kernels import total_variation_grad

    x = torch.randn(3, 4, 5, 6)
    with pytest.raises(ValueError, match=r"x must be a tensor \(X, Y, Z\) or \(C, X, Y, Z\)"):
        total_variation_grad(x[0, 0], torch.zeros(5, 6), 1.0)
    with pytest.raises(ValueError, match="grad must be a tensor of x's shape .* and layout"):
        total_variation_grad(x, torch.zeros(3, 4, 5, 7), 1.0)
    with pytest.raises(ValueError, match="grad must be a tensor of x's shape .* and layout"):
        total_variation_grad(channels_last(x), torch.zeros_like(x), 1.0)  # contiguous, x channels last
    with pytest.raises(ValueError, match="same dtype|dtype"):
        total_variation_grad(x, torch.zeros_like(x, dtype=torch.float64), 1.0)
    with pytest.raises(ValueError, match="weight must be a non-negative number"):
        total_variation_grad(x, torch.zeros_like(x), -1.0)
    grad = torch.ones(1, 1, 1)
    total_variation_grad(torch.randn(1, 1, 1), grad, 1.0)  # no neighbours: nothing added
    total_variation_grad(x[0], torch.zeros_like(x[0]), 0.0)
    assert grad.item() == 1.0
