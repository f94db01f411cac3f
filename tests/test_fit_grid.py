"""Dense grid fitting (`nvos.fit_grid`): a coloured ball seen by a ring of cameras, rendered through a ground-truth
:class:`Grid`, fitted back; priors, pruning, the box, clear errors, the CLI.

Measured on the 2-core dev CPU (Taichi CPU), the ball scene below (12 views of 24×32, one held out), the fit
:data:`FAST` (16³ on the box [-1, 1]³, 1024 rays a step, 100 steps, ~5 s): held-out PSNR 19.9 dB at the start (the
background colour started at the photos' border colour), 19.7 dB for the training photos' mean colour,
24.2 dB fitted; voxels inside the ball 26× as opaque as those outside. The bounds leave ~1.3 dB and 10× of
slack.
"""

import math
from dataclasses import fields

import numpy as np
import pytest
import torch

import nvos.fit_grid as fit_grid_module
import nvos_kernels as nk
from nvos.camera import Camera, look_at
from nvos.cli import main
from nvos.exposure import Exposure
from nvos.fit import FitConfig, budget_line, resolve_budget
from nvos.fit_grid import (
    GridFitConfig,
    add_total_variation_grad,
    binary_entropy,
    border_colour,
    camera_box,
    composited_depth_spread,
    composited_sample_color,
    empty_below,
    fit_box,
    fit_grid,
    grid_options,
    grid_shape,
    seen_voxels,
    total_variation,
)
from nvos.metrics import psnr
from nvos.scene import Scene
from nvos.volumes import Grid

BACKGROUND = np.array([0.2, 0.3, 0.4])
#: the fit before the defaults took the harmonics (after half the budget) and the weight's spread: view-independent
#: colour, no spread prior — the recipe each test of one change measures that change against
RECIPE = dict(sh_degree=0, depth_spread=0.0)
#: a quick fit of the ball scene (module docstring), on :data:`RECIPE`
FAST = dict(resolution=16, rays_per_step=1024, steps=100, box="-1,-1,-1,1,1,1", eval_every=0, progress=False,
            time_limit=0, **RECIPE)
#: the recovery bound over the flat-colour baseline (module docstring)
MIN_GAIN_OVER_FLAT = 3.0


def ball_grid(n: int = 24) -> tuple[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor]:
    """A ball of radius 0.6, slightly off centre, colour varying along x, y, z, in the box [-1, 1]³."""
    lo, hi = np.full(3, -1.0), np.full(3, 1.0)
    c = (np.arange(n) + 0.5) / n * 2 - 1
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    r = np.sqrt((x - 0.1) ** 2 + y**2 + (z + 0.05) ** 2)
    density = np.where(r < 0.6, 30.0, 0.0).astype(np.float32)
    color = np.clip(np.stack([0.5 + 0.4 * x, 0.5 + 0.4 * y, 0.5 - 0.4 * z]), 0, 1).astype(np.float32)
    return lo, hi, torch.from_numpy(density), torch.from_numpy(color)


def ball_scene() -> tuple[Scene, Grid]:
    """(scene, ground-truth grid): 12 cameras on a wavy ring of radius 3 looking at the ball, 24×32 pixels."""
    lo, hi, density, color = ball_grid()
    h, w = 24, 32
    K = np.array([[1.3 * w, 0, (w - 1) / 2], [0, 1.3 * w, (h - 1) / 2], [0, 0, 1.0]])
    cams = []
    for k in range(12):
        a = 2 * np.pi * k / 12
        R, t = look_at(np.array([3 * np.cos(a), 0.8 * np.sin(3 * a), 3 * np.sin(a)]), np.zeros(3),
                       np.array([0.0, -1.0, 0.0]))
        cams.append(Camera(K, R, t, w, h))
    gt = Grid(density, color, lo, hi, cams[0], background=BACKGROUND)
    images = np.stack([gt.render(c)[0].clamp(0, 1).numpy().transpose(1, 2, 0) for c in cams]).astype(np.float32)
    return Scene(images, cams, 2.0, 4.0, reference=0, test=5), gt


@pytest.fixture(scope="module")
def ball():
    return ball_scene()


@pytest.fixture(scope="module")
def fitted(ball):
    return fit_grid(ball[0], None, GridFitConfig(**FAST))


def flat_psnr(scene: Scene) -> float:
    """PSNR of the test view painted in the training photos' mean colour."""
    train = [i for i in range(len(scene)) if i != scene.test]
    mean = scene.images[train].mean((0, 1, 2))
    return psnr(np.broadcast_to(mean, scene.images[scene.test].shape), scene.images[scene.test])


def test_fit_improves_on_the_start_and_on_a_flat_colour(ball, fitted):
    scene, _ = ball
    start = fit_grid(scene, None, GridFitConfig(**{**FAST, "steps": 0}))
    name = scene.names[scene.test]
    assert list(fitted.heldout_psnr) == [name]
    assert fitted.heldout_psnr[name] > start.heldout_psnr[name] + 3
    assert fitted.heldout_psnr[name] > flat_psnr(scene) + MIN_GAIN_OVER_FLAT
    assert fitted.train_psnr > fitted.heldout_psnr[name] - 3
    assert 0 <= fitted.heldout_fog[name] <= 1 and 0 < fitted.heldout_ssim[name] <= 1
    grid = fitted.volume
    assert isinstance(grid, Grid) and grid.shape == (16, 16, 16) and start.volume.shape == (16, 16, 16)
    assert np.abs(grid.background - BACKGROUND).max() < 0.1  # the learnt background colour
    assert fitted.info["levels"] == [[4, 4, 4], [8, 8, 8], [16, 16, 16]] and fitted.info["steps"] == 100


def test_fitted_density_sits_on_the_ball(ball, fitted):
    """The fit puts its opacity into the true ball: voxels inside are many times as opaque as those outside."""
    _, gt = ball
    grid = fitted.volume
    truth = torch.nn.functional.interpolate(gt.density[None, None], size=grid.shape, mode="trilinear")[0, 0] > 1
    assert float(grid.alpha[truth].mean()) > 2.5 * float(grid.alpha[~truth].mean())  # measured: 26x


def test_total_variation_lowers_a_noise_measure(ball):
    scene, _ = ball
    config = dict(FAST, steps=60, upsample_at="")
    plain = fit_grid(scene, None, GridFitConfig(**config, tv_density=0.0, tv_color=0.0))
    smooth = fit_grid(scene, None, GridFitConfig(**config, tv_density=1e-4, tv_color=1e-4))
    for name in ("color", "density"):  # measured: 4.73 -> 0.27 and 2.91 -> 0.75
        assert float(total_variation(getattr(smooth.volume, name))) < 0.5 * float(total_variation(
            getattr(plain.volume, name)))
    view = scene.names[scene.test]
    assert smooth.heldout_psnr[view] > plain.heldout_psnr[view] - 1.5  # measured: 24.2 -> 23.3 dB


def test_total_variation_gradient_is_added_as_autograd_would():
    x = (torch.randn(3, 5, 6, 7, generator=torch.Generator().manual_seed(0)) * 0.8).requires_grad_()
    (0.3 * total_variation(x)).backward()
    expected, x.grad = x.grad.clone(), None
    add_total_variation_grad(x, 0.3)
    torch.testing.assert_close(x.grad, expected)


def test_total_variation_is_the_same_prior_at_every_resolution():
    """A smooth field sampled at two resolutions has (nearly) the same prior; a constant has none."""
    def ramp(n: int) -> torch.Tensor:
        c = (torch.arange(n) + 0.5) / n
        return (0.3 * c).view(n, 1, 1).expand(n, n, n).contiguous()

    assert float(total_variation(torch.ones(8, 8, 8))) == 0
    coarse, fine = float(total_variation(ramp(16))), float(total_variation(ramp(64)))
    assert coarse == pytest.approx(fine, rel=0.1) and coarse == pytest.approx(0.5 * 0.3**2, rel=0.1)


def test_pruning_leaves_renderings_within_its_bound(ball):
    """A faint fog added to the true ball is exactly what pruning removes: the renderings go back to the clean
    grid's, having moved by no more than the bound of :func:`empty_below`."""
    scene, gt = ball
    unit, below = float(gt.edge.min()), 1e-3
    fog = -np.log1p(-2e-4) / unit  # every voxel 2e-4 opaque
    foggy = Grid(gt.density + fog, gt.color, gt.lo, gt.hi, gt.camera, gt.step, gt.background)
    empty = empty_below(foggy.density, unit, below)
    assert empty.any() and not empty.all()
    pruned = Grid(torch.where(empty, 0.0, foggy.density), gt.color, gt.lo, gt.hi, gt.camera, gt.step, gt.background)
    longest = float(np.linalg.norm(gt.hi - gt.lo))  # no ray runs longer through the box
    bound = 2 * (1 - np.exp(np.log1p(-below) / unit * longest))
    for cam in scene.cameras[:4]:
        a, b = foggy.render(cam)[0], pruned.render(cam)[0]
        assert 1e-4 < float((a - b).abs().max()) <= bound
        torch.testing.assert_close(b, gt.render(cam)[0], atol=1e-4, rtol=0)  # the fog left inside the ball


def test_pruning_in_the_fit_empties_space_and_keeps_the_picture(ball):
    scene, _ = ball
    config = dict(FAST, steps=80)
    keep_all = fit_grid(scene, None, GridFitConfig(**config, prune_below=0.0))
    pruned = fit_grid(scene, None, GridFitConfig(**config, prune_below=0.01))
    assert pruned.info["kept"] < 0.5 * keep_all.info["kept"]  # measured: 1.0 -> 0.20, 24.4 -> 23.9 dB
    name = scene.names[scene.test]
    assert pruned.heldout_psnr[name] > keep_all.heldout_psnr[name] - 1.5


def test_box_from_the_cameras_holds_all_the_content(ball):
    scene, gt = ball
    lo, hi = camera_box(scene.cameras, scene.near, scene.far)
    content = gt.world_points(torch.nonzero(gt.density > 0).numpy())
    assert (content >= lo).all() and (content <= hi).all()
    assert np.allclose(fit_box(scene, list(range(len(scene)))), (lo, hi))
    # every training camera sees each voxel of the ball
    seen = seen_voxels(scene.cameras, lo, hi, grid_shape(lo, hi, 16), min_views=len(scene))
    inside = grid_shape(lo, hi, 16)
    centre = tuple(int(np.floor((0 - lo[a]) / (hi[a] - lo[a]) * inside[a])) for a in range(3))
    assert seen[centre]
    assert np.allclose(fit_box(scene, [0], "-1,-2,-3,1,2,3"), (np.array([-1.0, -2, -3]), np.array([1.0, 2, 3])))


def test_binary_entropy_is_zero_for_clear_rays_and_largest_for_half_opaque_ones():
    assert float(binary_entropy(torch.tensor([0.0, 1.0]))) < 1e-4
    assert float(binary_entropy(torch.tensor([0.5]))) == pytest.approx(np.log(2))
    assert float(binary_entropy(torch.tensor([0.1]))) < float(binary_entropy(torch.tensor([0.4])))


def test_background_starts_at_the_photos_border_colour(ball):
    assert np.allclose(border_colour(ball[0].images), BACKGROUND, atol=0.02)


def test_grid_shape_keeps_voxels_cubic():
    assert grid_shape(np.zeros(3), np.array([2.0, 1.0, 0.5]), 16) == (16, 8, 4)


def test_fit_runs_with_exp_activation_and_every8_holdout(ball):
    scene, _ = ball
    result = fit_grid(scene, 1, GridFitConfig(**{**FAST, "steps": 20, "activation": "exp", "holdout": "every8",
                                                 "jitter": False, "opacity_entropy": 0.01}))
    assert list(result.heldout_psnr) == [scene.names[0], scene.names[8]]
    assert result.info["reference"] == scene.names[1]


def shiny_scene(scene: Scene, gt: Grid) -> Scene:
    """The ball with a colour that changes with the viewing direction (a degree-1 coefficient on red and blue)."""
    sh = torch.zeros(9, *gt.shape)
    sh[6], sh[8] = 0.5, -0.5  # the coefficient of Y_3 (−C₁x): red and blue swap from one side of the ring to the other
    shiny = Grid(gt.density, torch.cat([gt.color, sh]), gt.lo, gt.hi, gt.camera, background=BACKGROUND)
    images = np.stack([shiny.render(c)[0].clamp(0, 1).numpy().transpose(1, 2, 0) for c in scene.cameras])
    return Scene(images.astype(np.float32), scene.cameras, scene.near, scene.far, reference=0, test=5)


def test_spherical_harmonics_fit_a_view_dependent_colour(ball):
    """On the shiny ball (:func:`shiny_scene`) a fit of degree 1 renders the held-out view far better than an RGB
    fit, which can only average the views."""
    views = shiny_scene(*ball)
    name = views.names[views.test]
    rgb = fit_grid(views, None, GridFitConfig(**FAST))
    harmonics = fit_grid(views, None, GridFitConfig(**{**FAST, "sh_degree": 1, "sh_from": 0.0}))
    assert rgb.volume.sh_degree == 0 and harmonics.volume.sh_degree == 1 and harmonics.volume.color.shape[0] == 12
    assert harmonics.heldout_psnr[name] > rgb.heldout_psnr[name] + 3  # measured: 18.2 -> 24.5 dB


def test_the_default_fit_renders_the_shiny_ball_better_than_the_recipe(ball):
    """Today's defaults (degree-1 harmonics from half the budget on, the weight's spread 1 beyond a tenth of the
    box) against :data:`RECIPE` on the shiny ball, 300 steps: measured held out 21.5 -> 24.4 dB, fog 0.32 -> 0.25 (on
    the plain ball, which has no view-dependent colour, 31.2 -> 29.6 dB and fog 0.25 -> 0.31: the defaults cost
    there)."""
    views = shiny_scene(*ball)
    name = views.names[views.test]
    settings = {k: v for k, v in FAST.items() if k not in RECIPE} | {"steps": 300}
    recipe = fit_grid(views, None, GridFitConfig(**settings, **RECIPE))
    default = fit_grid(views, None, GridFitConfig(**settings))
    assert default.volume.sh_degree == 1
    assert default.heldout_psnr[name] > recipe.heldout_psnr[name] + 2.0, (recipe.heldout_psnr, default.heldout_psnr)
    assert default.heldout_fog[name] < recipe.heldout_fog[name], (recipe.heldout_fog, default.heldout_fog)


def test_spherical_harmonics_held_back_until_sh_from(ball, fitted):
    """Before ``sh_from`` of the budget the harmonics neither train nor render: held back for the whole fit (100
    steps, the last at progress 0.99), a degree-1 fit is the RGB fit — the same picture, every coefficient 0."""
    scene, _ = ball
    name = scene.names[scene.test]
    held = fit_grid(scene, None, GridFitConfig(**{**FAST, "sh_degree": 1, "sh_from": 0.995}))
    assert held.volume.sh_degree == 1 and not held.volume.color[3:].any()
    assert held.heldout_psnr[name] == pytest.approx(fitted.heldout_psnr[name], abs=1e-3)
    late = fit_grid(scene, None, GridFitConfig(**{**FAST, "sh_degree": 1, "sh_from": 0.5}))
    assert late.volume.color[3:].abs().max() > 1e-3  # trained once the budget passed half


def test_exposure_gains_render_photos_of_changing_brightness_better_with_less_fog(ball):
    """The ball's photos at gains that change smoothly around the ring (±25 %, each channel its own phase): a fit
    with a gain per photo renders the held-out view better, from the gain its neighbours predict, with less fog,
    and even without that gain (its colour is the photos' mean appearance, not the views' differences baked in as
    floaters). Measured (300 steps): 25.8 -> 29.6 dB (26.5 without the gain), fog 0.30 -> 0.25."""
    scene, _ = ball
    phase = np.array([0.0, 0.5, 1.0])
    gains = np.stack([1 + 0.25 * np.sin(2 * np.pi * k / 12 + phase) for k in range(12)]).astype(np.float32)
    views = Scene(np.clip(scene.images * gains[:, None, None, :], 0, 1), scene.cameras, scene.near, scene.far,
                  reference=0, test=5)
    name = views.names[views.test]
    settings = {**FAST, "steps": 300}
    plain = fit_grid(views, None, GridFitConfig(**settings))
    exposed = fit_grid(views, None, GridFitConfig(**settings, exposure=True))
    assert exposed.heldout_psnr[name] > plain.heldout_psnr[name] + 2.0, (plain.heldout_psnr, exposed.heldout_psnr)
    assert exposed.info["heldout_psnr_without_gain"][name] > plain.heldout_psnr[name]
    assert exposed.heldout_fog[name] < plain.heldout_fog[name] - 0.02, (plain.heldout_fog, exposed.heldout_fog)
    learnt = np.array([exposed.info["exposure"][n] for n in views.names if n != name])
    assert np.allclose(np.exp(np.log(learnt).mean(0)), 1, atol=1e-4)  # the gains' geometric mean is 1
    truth = np.delete(gains, views.test, 0) / np.exp(np.log(np.delete(gains, views.test, 0)).mean(0))
    assert np.corrcoef(learnt.ravel(), truth.ravel())[0, 1] > 0.8  # the photos' own gains, up to the mean


def test_exposure_gain_of_a_new_view_is_interpolated_from_its_neighbours():
    cams = [Camera(np.eye(3), np.eye(3), np.array([-float(k), 0, 0]), 4, 4) for k in range(6)]  # centres x = k
    exposure = Exposure(cams, "cpu")
    with torch.no_grad():
        exposure.log_gain[:] = torch.tensor(np.log([[1.0, 1, 1], [2, 2, 2], [1, 1, 1], [1, 1, 1], [1, 1, 1],
                                                    [1, 1, 1]]))
    mean = np.exp(np.log(2) / 6)  # the normalisation divides every gain by the geometric mean
    assert np.allclose(exposure.for_camera(cams[1]), 2 / mean)  # a training camera: its own gain
    between = Camera(np.eye(3), np.eye(3), np.array([-0.5, 0, 0]), 4, 4)  # halfway between 0 and 1
    expected = np.exp((2 * np.log(1) + 2 * np.log(2) + np.log(1) / 1.5 + np.log(1) / 2.5) /
                      (2 + 2 + 1 / 1.5 + 1 / 2.5)) / mean
    assert np.allclose(exposure.for_camera(between), expected)
    rgb = torch.ones(2, 3)
    assert torch.allclose(exposure(rgb, torch.tensor([1, 0])), exposure.gains()[[1, 0]])


def test_pyramid_renders_better_and_puts_the_opacity_on_the_ball(ball, fitted):
    """The raw density and colour logits as the grid plus coarser copies (``pyramid``, the MPI fit's
    parametrisation in three axes): measured 24.2 -> 31.8 dB held out with 3 copies, fog share 0.75 -> 0.25,
    voxels inside the ball 26x -> 153x as opaque as those outside."""
    scene, gt = ball
    name = scene.names[scene.test]
    pyramid = fit_grid(scene, None, GridFitConfig(**FAST, pyramid=3))
    assert pyramid.volume.shape == fitted.volume.shape
    assert pyramid.heldout_psnr[name] > fitted.heldout_psnr[name] + 3, (fitted.heldout_psnr, pyramid.heldout_psnr)
    assert pyramid.heldout_fog[name] < fitted.heldout_fog[name] - 0.2, (fitted.heldout_fog, pyramid.heldout_fog)
    grid = pyramid.volume
    truth = torch.nn.functional.interpolate(gt.density[None, None], size=grid.shape, mode="trilinear")[0, 0] > 1
    assert float(grid.alpha[truth].mean()) > 50 * float(grid.alpha[~truth].mean())


def test_composited_sample_color_is_the_weighted_spread_of_the_samples_colours():
    """``Σ_k w_k mean_rgb (c_k − t)²`` from the three composites, exactly where a ray's colour is the same in every
    voxel."""
    density = torch.rand(4, 4, 4) * 3
    colour = torch.tensor([0.2, 0.5, 0.7]).view(3, 1, 1, 1).expand(3, 4, 4, 4)
    values = torch.cat([colour, colour.square().sum(0, keepdim=True)])
    origins = torch.tensor([[-1.0, 0.4, 0.6], [-1.0, 0.3, 0.2]])
    directions = torch.tensor([[1.0, 0.1, 0.0], [1.0, 0.0, 0.2]])
    image, opacity = nk.grid_composite(density, values, (0, 0, 0), (1, 1, 1), origins, directions, 0.0, math.inf, 0.05,
                                       backend="torch")
    target = torch.tensor([[0.1, 0.5, 0.9], [0.3, 0.3, 0.3]])
    want = opacity * (colour[:, 0, 0, 0] - target).square().mean(1)
    assert torch.allclose(composited_sample_color(image[:3], image[3], opacity, target), want, atol=1e-6)
    assert float(composited_sample_color(image[:3], image[3], opacity, colour[:, 0, 0, 0].expand(2, 3)).max()) < 1e-6


def test_composited_depth_spread_is_the_weighted_variance_of_the_samples_depths():
    """``Σ_k w_k (t_k − t̄)²`` from the composite's depth rows, against the samples' own depths and weights (the
    torch twin's march), in a box off the origin, for rays that cross it at an angle (directions not unit)."""
    from nvos_kernels._torch.grid import march_samples

    lo, hi = (-0.5, 0.2, 1.0), (1.5, 1.0, 2.2)
    density = torch.rand(32, 16, 24, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 4
    origins = torch.tensor([[-1.0, 0.5, 1.4], [0.4, -0.6, 1.3], [0.6, 0.6, 0.0]], dtype=torch.float64)
    directions = torch.tensor([[1.0, 0.1, 0.2], [0.1, 1.0, 0.3], [0.0, 0.05, 1.0]], dtype=torch.float64) * 1.7
    step = 0.01
    for backend in ("torch", "taichi"):
        image, opacity = nk.grid_composite(density, density.new_zeros((0, *density.shape)), lo, hi, origins,
                                           directions, 0.0, math.inf, step, depths=True, backend=backend)
        got = composited_depth_spread(image[0], image[1], opacity)
        unit = torch.nn.functional.normalize(directions, dim=1)
        t, alpha = march_samples(density, lo, hi, origins, unit, torch.zeros(3, dtype=torch.float64),
                                 torch.full((3,), math.inf, dtype=torch.float64), step, None)[:2]
        w = alpha * torch.cumprod(torch.cat([torch.ones(3, 1, dtype=torch.float64), 1 - alpha[:, :-1]], 1), 1)
        mean = (w * t).sum(1) / w.sum(1)
        want = (w * (t - mean[:, None]).square()).sum(1)
        assert (opacity > 0.5).all() and (want > 1e-3).all()
        assert torch.allclose(got, want, rtol=1e-6, atol=1e-9), (backend, got, want)
    one = torch.zeros_like(density)
    one[16, 8, 12] = 1e3  # the weight in one voxel: no spread
    image, opacity = nk.grid_composite(one, one.new_zeros((0, *one.shape)), lo, hi, origins[:1], directions[:1],
                                       0.0, math.inf, step, depths=True, backend="torch")
    assert float(composited_depth_spread(image[0], image[1], opacity)) < 1e-4


def test_depth_spread_renders_better_with_less_fog():
    """The weight's spread along the rays beyond a tenth of the box (``depth_spread`` 1, ``spread_margin`` 0.1) on
    the ``orbit`` preset's tiny photos (48×36, 23 training views; 48 voxels along the box, 600 steps of 1,024 rays):
    measured held out 19.75 -> 22.50 dB, fog share 0.370 -> 0.309 (fit seed 1: 20.48 -> 22.47, 0.378 -> 0.298). Without
    the margin the prior buys nothing here (19.72 dB at weight 0.1; at 1 the fit forms nothing)."""
    from nvos.synthetic import make_scene

    scene = make_scene("orbit", "tiny")
    name = scene.names[scene.test]
    settings = dict(resolution=48, steps=600, rays_per_step=1024, time_limit=0, eval_every=0, progress=False,
                    sh_degree=0)
    plain = fit_grid(scene, None, GridFitConfig(**settings, depth_spread=0.0))
    spread = fit_grid(scene, None, GridFitConfig(**settings, depth_spread=1.0))
    assert spread.heldout_psnr[name] > plain.heldout_psnr[name] + 1.0, (plain.heldout_psnr, spread.heldout_psnr)
    assert spread.heldout_fog[name] < plain.heldout_fog[name] - 0.03, (plain.heldout_fog, spread.heldout_fog)


@pytest.mark.parametrize("sh_degree", [0, 1])
def test_the_extra_channels_leave_the_rays_colour_as_it_is(sh_degree):
    """Rendering the training rays with the per-sample colour loss, the depth spread, both or neither: the same
    colour and opacity (the extra channels are peeled off in the order they were added), each loss where asked."""
    model = fit_grid_module._GridModel((8, 8, 8), np.full(3, -1.0), np.full(3, 1.0), 0.25, 0.0, "softplus",
                                       BACKGROUND, torch.device("cpu"), sh_degree)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        model.raw.copy_(torch.randn(model.raw.shape, generator=g))
        model.color_logit.copy_(torch.randn(model.color_logit.shape, generator=g))
        model.sh.copy_(0.1 * torch.randn(model.sh.shape, generator=g))
    origins = torch.tensor([[-2.0, 0.1, 0.2], [0.3, -2.0, -0.1], [0.0, 0.2, 2.0]])
    directions = torch.nn.functional.normalize(torch.tensor([[1.0, 0.05, 0.1], [0.1, 1.0, 0.0], [0.0, -0.1, -1.0]]),
                                               dim=1)
    target = torch.rand(3, 3, generator=g)
    plain = model.render_rays(origins, directions, 0.0, "torch")
    assert plain.sample_color is None and plain.depth_spread is None
    for target_, spread in ((target, None), (None, 0.0), (target, 0.0)):
        got = model.render_rays(origins, directions, 0.0, "torch", target_, spread)
        assert torch.allclose(got.rgb, plain.rgb, atol=1e-6) and torch.allclose(got.opacity, plain.opacity)
        assert (got.sample_color is not None) == (target_ is not None)
        assert (got.depth_spread is not None) == (spread is not None)
        if spread is not None:
            assert (got.depth_spread > 0).all()
            margin = model.render_rays(origins, directions, 0.0, "torch", target_, 0.05).depth_spread
            want = (got.depth_spread - 0.05 ** 2 * got.opacity).clamp(min=0)  # the margin's share of each ray
            assert torch.allclose(margin, want, atol=1e-7) and (margin < got.depth_spread).all()


def test_a_fit_that_forms_nothing_is_an_error_not_an_empty_grid():
    """``orbit``'s tiny photos in 300 steps at 48 voxels: the photos explained by the background colour, every voxel
    below ``prune_below`` — the fit says so instead of returning a grid that renders nothing; with the opacity
    entropy held back until the first up-sampling it forms."""
    from nvos.synthetic import make_scene

    scene = make_scene("orbit", "tiny")
    settings = dict(resolution=48, steps=300, time_limit=0, eval_every=0, progress=False, **RECIPE)
    with pytest.raises(ValueError, match="the fitted grid is empty after 300 steps.*fit longer"):
        fit_grid(scene, None, GridFitConfig(**settings))
    # the entropy prior from the first up-sampling on: the same fit forms (measured 30.2 dB held out)
    late = fit_grid(scene, None, GridFitConfig(**settings, entropy_from=0.1))
    assert late.heldout_psnr[scene.names[scene.test]] > 25.0, late.heldout_psnr


def _model_in(lo: float, hi: float, n: int) -> fit_grid_module._GridModel:
    return fit_grid_module._GridModel((n, n, n), np.full(3, lo), np.full(3, hi), (hi - lo) / n, 0.0, "softplus",
                                      BACKGROUND, torch.device("cpu"))


def test_upsampling_onto_a_sub_box_keeps_the_field_where_it_was():
    """The coarsest level's parameters resampled onto a smaller box: a field linear in world position is the same
    at the new voxel centres (trilinear sampling keeps it exactly), the box and sample spacing are the new ones."""
    model = _model_in(-2.0, 2.0, 8)
    centres = fit_grid_module.voxel_centres(model.lo, model.hi, model.shape, "cpu")
    x, y, z = torch.meshgrid(*centres, indexing="ij")
    with torch.no_grad():
        model.raw.copy_(0.5 * x - 0.25 * y + z)
        model.color_logit.copy_(torch.stack([x, y, z]))
    box = (np.array([-1.0, -0.5, 0.0]), np.array([1.0, 1.5, 1.0]))
    model.upsample((10, 10, 5), box)
    assert model.shape == (10, 10, 5) and np.allclose(model.lo, box[0]) and np.allclose(model.hi, box[1])
    x, y, z = torch.meshgrid(*fit_grid_module.voxel_centres(*box, (10, 10, 5), "cpu"), indexing="ij")
    assert torch.allclose(model.raw, 0.5 * x - 0.25 * y + z, atol=1e-5)
    assert torch.allclose(model.color_logit, torch.stack([x, y, z]), atol=1e-5)
    assert model.keep.all() and model.step == pytest.approx(0.5 * 0.2)


def test_surface_box_bounds_the_surfaces_the_rays_end_on():
    """A solid cube [-0.5, 0.5]³ in a box [-2, 2]³ seen from six sides: the box of the points of largest weight is
    the cube padded by a voxel; rays through fog alone (each sample weighing little) leave the box as it was."""
    model = _model_in(-2.0, 2.0, 16)
    centres = fit_grid_module.voxel_centres(model.lo, model.hi, model.shape, "cpu")
    inside = torch.stack(torch.meshgrid(*centres, indexing="ij")).abs().amax(0) < 0.5
    with torch.no_grad():
        model.raw.copy_(torch.where(inside, 60.0, -30.0))
    steps = torch.linspace(-0.4, 0.4, 9)
    across = torch.stack(torch.meshgrid(steps, steps, indexing="ij"), -1).reshape(-1, 2)
    origins, directions = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            o = torch.zeros(len(across), 3)
            o[:, [a for a in range(3) if a != axis]] = across
            o[:, axis] = -3.0 * sign
            d = torch.zeros(len(across), 3)
            d[:, axis] = sign
            origins.append(o)
            directions.append(d)
    origins, directions = torch.cat(origins), torch.cat(directions)
    lo, hi = model.surface_box(origins, directions, "torch")
    edge = 0.25
    assert (lo >= -0.5 - 1.5 * edge).all() and (lo <= -0.5 + 0.5 * edge).all(), lo
    assert (hi <= 0.5 + 1.5 * edge).all() and (hi >= 0.5 - 0.5 * edge).all(), hi
    with torch.no_grad():
        model.raw.fill_(-4.0)  # a faint fog everywhere: no sample weighs SURFACE_WEIGHT
    lo, hi = model.surface_box(origins, directions, "torch")
    assert np.array_equal(lo, model.lo) and np.array_equal(hi, model.hi)


def test_composited_sample_color_renders_better_with_less_fog(ball, fitted):
    """The per-sample colour loss (DVGO's weight_rgbper) at 0.3: measured 24.2 -> 25.2 dB held out, fog share 0.75
    -> 0.48 (0.1: 24.8 dB, 0.70; 1: 23.2 dB, 0.48, the loss outweighing the photos: train 25.3 -> 21.2 dB)."""
    scene, _ = ball
    name = scene.names[scene.test]
    spread = fit_grid(scene, None, GridFitConfig(**FAST, sample_color=0.3))
    assert spread.heldout_psnr[name] > fitted.heldout_psnr[name] + 0.5, (fitted.heldout_psnr, spread.heldout_psnr)
    assert spread.heldout_fog[name] < fitted.heldout_fog[name] - 0.15, (fitted.heldout_fog, spread.heldout_fog)


@pytest.mark.parametrize("change, message", [
    (dict(pyramid=9), "pyramid must be in"),
    (dict(entropy_from=1.0), "entropy_from must be in"),
    (dict(seed=1.0), "seed must be an integer"),
    (dict(box="1,0,0,0,1,1"), "box needs x0 < x1"),
    (dict(box="0,0,0,1,1"), "box must be six numbers"),
    (dict(resolution=3), "resolution must be >= 4"),
    (dict(resolution=4, upsample_at="0.1,0.2,0.3"), "cannot be halved"),
    (dict(upsample_at="0.5,0.2"), "upsample_at must be increasing"),
    (dict(preset="huge"), "preset must be one of"),
    (dict(activation="relu"), "activation must be one of"),
    (dict(init_opacity=1.0), "init_opacity must be in"),
    (dict(prune_below=1.0), "prune_below must be in"),
    (dict(sh_degree=3), "sh_degree must be 0, 1 or 2"),
    (dict(sh_degree=1, sh_from=1.0), "sh_from must be in"),
    (dict(exposure=True, lr_exposure=-1.0), "lr_exposure must be >= 0"),
    (dict(sample_color=-1.0), "sample_color must be >= 0"),
    (dict(lr_decay=0.0), "lr_decay must be in"),
    (dict(holdout="every1"), "everyN"),
    (dict(box="0,20,0,1,21,1"), "no voxel of the box"),
])
def test_bad_inputs_are_clear_errors(ball, change, message):
    with pytest.raises(ValueError, match=message):
        fit_grid(ball[0], None, GridFitConfig(**{**FAST, "steps": 1, **change}))


def test_presets_and_budget():
    assert GridFitConfig().final_resolution() == 160 and GridFitConfig().rays() == 4096
    assert GridFitConfig(preset="paper").final_resolution() == 512 and GridFitConfig(preset="paper").rays() == 8192
    assert GridFitConfig(preset="paper", resolution=64).final_resolution() == 64
    assert resolve_budget(GridFitConfig()).time_limit == 300 and resolve_budget(GridFitConfig(device="cuda")
                                                                                 ).time_limit == 0
    assert "3000 steps or 300 s on cpu" in budget_line(GridFitConfig())


def test_options_named_like_the_mpi_fits_mean_the_same():
    """`nvos fit` gives a field of both configs one flag: its default must be the same in both."""
    mpi = {f.name: f.default for f in fields(FitConfig)}
    grid = {f.name: f.default for f in fields(GridFitConfig)}
    shared = set(mpi) & set(grid)
    assert {"holdout", "steps", "time_limit", "device", "seed"} <= shared
    assert {k: mpi[k] for k in shared} == {k: grid[k] for k in shared}
    assert set(grid_options()) == set(grid) - shared


def test_cli_fit_grid_writes_a_grid(tmp_path, capsys):
    out = tmp_path / "g.npz"
    args = ["fit", "synthetic:easy:tiny", "--volume", "grid", "--steps", "4", "--resolution", "8",
            "--rays-per-step", "256", "--no-progress", "--time-limit", "0", "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "fit budget: 4 steps" in text and "fitted grid" in text and "wrote" in text
    grid = Grid.load(out)
    assert max(grid.shape) == 8


def test_cli_fit_flags_of_the_other_kind_are_clear_errors(tmp_path, capsys):
    assert main(["fit", "synthetic:easy:tiny", "--resolution", "8", "--no-progress"]) == 2
    assert "--resolution apply only to --volume grid" in capsys.readouterr().err
    assert main(["fit", "synthetic:easy:tiny", "--volume", "grid", "--planes", "8", "--no-progress"]) == 2
    assert "--planes apply only to --volume mpi" in capsys.readouterr().err


def test_the_colour_parameters_and_their_gradients_stay_channels_last():
    """The fit keeps its colour logits and harmonics channels last (``nvos_kernels.channels_last``) through a
    step, its composited values and gradients too, and after up-sampling: the layout in which the composite
    reads a sample's channels together."""
    import nvos_kernels as nk
    from nvos_kernels._validate import is_channels_last

    model = fit_grid_module._GridModel((8, 8, 8), np.full(3, -1.0), np.full(3, 1.0), 0.25, 0.0, "softplus",
                                       BACKGROUND, torch.device("cpu"), 1)
    origins = torch.tensor([[-2.0, 0.1, 0.2], [0.3, -2.0, -0.1]])
    directions = torch.tensor([[1.0, 0.05, 0.1], [0.1, 1.0, 0.0]])
    for _ in range(2):
        assert is_channels_last(model.color_logit) and is_channels_last(model.sh)
        assert is_channels_last(fit_grid_module._stacked(model.color()))
        model.render_rays(origins, directions, 0.0, "taichi", spread=0.1).rgb.sum().backward()
        assert is_channels_last(model.color_logit.grad) and is_channels_last(model.sh.grad)
        model.upsample((10, 9, 8))
    assert nk.channels_last(model.sh) is model.sh
