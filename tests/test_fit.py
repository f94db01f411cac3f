"""MPI fitting (`nvos.fit`): recovers a tiny synthetic capture, keeps its selection, clear errors, CLI.

Bounds measured on the 2-core dev CPU (Taichi CPU), easy/tiny scene (36×48, 20 views), the fit
below (24 planes, 60 steps of 2 views, ~2 s, the default priors, start and 4 coarser copies): held-out
PSNR 31.9 dB, fog share 0.06 (the ground-truth MPI itself renders the held-out view at only 24.9 dB:
it is a 24-plane discretisation of the true surfaces); test-view selection IoU 0.915 with the fitted
MPI vs 0.971 with the ground-truth one (without the copies 32.4 dB, 0.11, 0.951: at 36×48 the
coarsest copy is 4×5 voxels; 0.74 before the distortion prior and the softer start: the selection
spilled into low-alpha voxels around the object that the ground truth leaves empty).
The bounds leave ~5 dB and ~0.24 IoU of slack.
"""

import numpy as np
import pytest
import torch

import nvos_kernels as nk
from nvos import MPI, SelectConfig, generate_scribbles, mask_metrics, select
from nvos.cli import main
from nvos.fit import (
    AUTO,
    LR_DECAY_MPI,
    FitConfig,
    auto_margin,
    auto_time_limit,
    budget_line,
    distortion_loss,
    fit,
    fit_mpi,
    holdout_views,
    ray_basis,
    reference_ray_weights,
    render_fitted,
    resolve_budget,
    sample_color_loss,
    score_views,
    sweep_init,
)
from nvos.metrics import psnr
from nvos.synthetic import make_scene

#: The recovery bounds (see the module docstring for what was measured).
MIN_HELDOUT_PSNR = 27.0
MAX_IOU_DROP = 0.3

FAST = dict(planes=24, steps=60, views_per_step=2, lr_alpha=0.3, lr_color=0.15, levels=1, progress=False,
            eval_every=0)


@pytest.fixture(scope="module")
def tiny():
    return make_scene("easy", "tiny")


@pytest.fixture(scope="module")
def fitted(tiny):
    return fit(tiny, None, FitConfig(**FAST))


def test_fit_recovers_held_out_view(tiny, fitted):
    assert list(fitted.heldout_psnr) == [tiny.names[tiny.test]]
    assert fitted.heldout_psnr[tiny.names[tiny.test]] > MIN_HELDOUT_PSNR
    assert fitted.train_psnr > MIN_HELDOUT_PSNR
    mpi = fitted.volume
    assert mpi.shape == (24, 36 + 2 * mpi.offset, 48 + 2 * mpi.offset) and mpi.color.shape[0] == 3
    assert 0 <= float(mpi.alpha.min()) and float(mpi.alpha.max()) <= 1
    # The held-out score is the PSNR of the MPI's own rendering.
    image = render_fitted(mpi, tiny.cameras[tiny.test]).numpy().transpose(1, 2, 0)
    assert psnr(image, tiny.images[tiny.test]) == pytest.approx(fitted.heldout_psnr[tiny.names[tiny.test]], abs=1e-3)


def test_fitted_selection_stays_close_to_ground_truth_selection(tiny, fitted):
    ref, test = tiny.reference, tiny.test
    scribbles = generate_scribbles(tiny.object_mask(ref), 0, view=ref)
    config = SelectConfig(progress=False, max_steps=150)
    iou = {}
    for name, mpi in (("gt", tiny.gt_volume), ("fit", fitted.volume)):
        mask, _ = select(mpi, scribbles, tiny.cameras[ref], config).render(tiny.cameras[test])
        iou[name] = mask_metrics(mask, tiny.object_mask(test))["iou"]
    assert iou["fit"] >= iou["gt"] - MAX_IOU_DROP, iou


def test_sweep_start_puts_the_weight_at_the_surface(tiny):
    """Stick breaking: the composite weights T_d α_d of the start are the softmax over planes, and
    the heaviest plane along reference rays lies near the true depth."""
    ref = tiny.cameras[tiny.reference]
    mpi = tiny.gt_volume
    hw = mpi.plane_camera.size
    from nvos.camera import plane_homography

    images = torch.from_numpy(tiny.images.transpose(0, 3, 1, 2).copy())
    H = torch.from_numpy(np.stack([plane_homography(mpi.plane_camera, c, mpi.depths) for c in tiny.cameras])).float()
    alpha, color = sweep_init(images, H, hw, temperature=0.002, window=3, backend="torch")
    assert alpha.shape == mpi.alpha.shape and color.shape == mpi.color.shape
    weights = reference_ray_weights(alpha)
    assert torch.allclose(weights.sum(0), torch.ones(hw), atol=2e-3)
    o = mpi.offset
    best = mpi.depths[weights.argmax(0)[o:-o, o:-o].numpy()]
    true = tiny.depth[tiny.reference]
    close = np.abs(1 / best - 1 / true) < 2.5 * np.abs(np.diff(1 / mpi.depths)).max()
    assert close.mean() > 0.6, close.mean()
    # And it renders the reference view roughly already.
    image, _ = nk.composite(alpha, color, backend="torch")
    assert psnr(image[:, o:-o, o:-o].numpy().transpose(1, 2, 0), tiny.images[tiny.reference]) > 18
    del ref


def test_auto_margin_covers_the_other_views(tiny):
    ref = tiny.cameras[tiny.reference]
    m = auto_margin(ref, tiny.cameras, tiny.near, tiny.far, cap=1000)
    assert m % 4 == 0 and 0 < m < 48
    assert auto_margin(ref, tiny.cameras, tiny.near, tiny.far, cap=3) == 3
    assert auto_margin(ref, [ref], tiny.near, tiny.far, cap=100) == 0


def test_view_dependent_basis_renders_like_base_colour_when_zero(tiny):
    mpi = tiny.gt_volume
    cam = tiny.cameras[tiny.test]
    coef = torch.zeros(6, *mpi.shape)
    with_basis = MPI(mpi.alpha, torch.cat([mpi.color, coef]), mpi.depths, mpi.camera, mpi.offset)
    torch.testing.assert_close(render_fitted(with_basis, cam), render_fitted(mpi, cam))
    b = ray_basis(mpi.camera, mpi.camera, 2)
    h, w = mpi.camera.size
    assert b.shape == (2, h, w) and abs(float(b[0].mean())) < 0.05 and float(b[0, 0, 0]) < 0 < float(b[0, 0, -1])


def test_fit_with_basis_and_coarse_to_fine_runs(tiny):
    config = FitConfig(**{**FAST, "steps": 4, "levels": 2, "basis": 2, "planes": 8, "holdout": "none"})
    result = fit(tiny, tiny.names[tiny.reference], config)
    assert result.volume.color.shape[0] == 3 + 6 and result.heldout_psnr == {}
    assert result.info["steps"] == 4 and np.isfinite(result.train_psnr)


def test_pyramid_starts_from_the_same_mpi_and_keeps_its_sum_across_levels():
    from nvos.fit import _Model

    alpha = torch.rand(5, 9, 13) * 0.8 + 0.1
    color = torch.rand(3, 5, 9, 13) * 0.8 + 0.1
    plain, pyramid = _Model(alpha, color, 0), _Model(alpha, color, 0, pyramid=3)
    for a, b in zip(plain.volumes(), pyramid.volumes(), strict=True):
        torch.testing.assert_close(a, b)  # the coarse copies start at zero
    alphas, colors = pyramid.parameters()
    assert [tuple(x.shape[-2:]) for x in alphas] == [(9, 13), (5, 7), (3, 4), (2, 2)] and len(colors) == 4
    with torch.no_grad():
        for x in alphas[1:] + colors[1:]:
            x.normal_()
    before = pyramid.volumes()
    pyramid.upsample((9, 13))  # the next level at the same size: the sum is baked into the planes
    for a, b in zip(before, pyramid.volumes(), strict=True):
        torch.testing.assert_close(a, b)
    assert all(float(x.abs().max()) == 0 for x in pyramid.parameters()[0][1:])


@pytest.fixture(scope="module")
def small():
    return make_scene("easy", "small")


def test_pyramid_renders_better_and_crisper(small):
    # easy/small (72x96, 19 training views), 24 planes, 150 steps of 2 views, two levels: the planes alone 33.4 dB
    # held out, fog share 0.077; with 4 coarser copies 35.0 dB, 0.022 (dev CPU)
    config = {**FAST, "steps": 150, "levels": 2}
    name = small.names[small.test]
    plain = fit(small, None, FitConfig(**config, pyramid=0))
    pyramid = fit(small, None, FitConfig(**config, pyramid=4))
    assert pyramid.heldout_psnr[name] > plain.heldout_psnr[name] + 0.5, (plain.heldout_psnr, pyramid.heldout_psnr)
    assert pyramid.heldout_fog[name] < plain.heldout_fog[name] - 0.02, (plain.heldout_fog, pyramid.heldout_fog)


def test_a_slower_finest_level_renders_better_and_crisper(small):
    # the same fit with the planes' own learning rate at 0.3 of the copies': 35.0 -> 35.5 dB held out, fog share
    # 0.022 -> 0.018 (dev CPU)
    config = {**FAST, "steps": 150, "levels": 2, "pyramid": 4}
    name = small.names[small.test]
    same = fit(small, None, FitConfig(**config, fine_lr=1.0))
    slower = fit(small, None, FitConfig(**config, fine_lr=0.3))
    assert slower.heldout_psnr[name] > same.heldout_psnr[name] + 0.25, (same.heldout_psnr, slower.heldout_psnr)
    assert slower.heldout_fog[name] < same.heldout_fog[name], (same.heldout_fog, slower.heldout_fog)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (dict(planes=1), "planes must be >= 2"),
        (dict(margin=-3), "margin must be >= 0"),
        (dict(levels=0), "levels must be >= 1"),
        (dict(views_per_step=0), "views_per_step must be >= 1"),
        (dict(basis=9), "basis must be in"),
        (dict(init="magic"), "init must be 'sweep' or 'uniform'"),
        (dict(temperature=0), "temperature must be > 0"),
        (dict(init_max_alpha=1.0), "init_max_alpha must be in"),
        (dict(lr_alpha=-1), "lr_alpha must be >= 0"),
        (dict(time_limit=-2), "time_limit must be >= 0"),
        (dict(device="gpu0"), "unknown device 'gpu0'"),
        (dict(holdout="view007"), "reference view 'view007' cannot be held out"),
        (dict(holdout=",".join(f"view{i:03d}" for i in range(20) if i != 7)), "at least two training views"),
        (dict(holdout="nope"), "no view named 'nope'"),
        (dict(holdout="every1"), "expected 'everyN' with N >= 2"),
        (dict(holdout="everyother"), "expected 'everyN'"),
        (dict(c2f="pyramid"), "c2f must be 'image' or 'grid'"),
        (dict(distortion=-1), "distortion must be >= 0"),
        (dict(sample_color=-0.1), "sample_color must be >= 0"),
        (dict(pyramid=-2), "pyramid must be in"),
        (dict(fine_lr=0), "fine_lr must be in"),
        (dict(fine_lr=1.5), "fine_lr must be in"),
        (dict(lr_decay=0), "lr_decay must be in"),
        (dict(lr_decay=1.5), "lr_decay must be in"),
    ],
)
def test_bad_inputs_are_clear_errors(tiny, change, message):
    with pytest.raises(ValueError, match=message):
        fit_mpi(tiny, None, FitConfig(**{**FAST, **change}))


def test_holdout_spec(tiny):
    ref = tiny.reference
    assert holdout_views(tiny, ref, "test") == [tiny.test]
    assert holdout_views(tiny, ref, "none") == []
    assert holdout_views(tiny, ref, "3, view001") == [1, 3]
    assert holdout_views(tiny, tiny.test, "test") == []
    assert holdout_views(tiny, ref, "every8") == [0, 8, 16]  # the LLFF protocol (reference view007)
    assert holdout_views(tiny, ref, "every5") == [0, 5, 10, 15]
    with pytest.raises(ValueError, match="holds out the reference view 'view007'"):
        holdout_views(tiny, ref, "every7")


def test_reference_ray_weights_are_the_mpi_rendering_weights(tiny):
    mpi = tiny.gt_volume
    alpha = torch.rand(mpi.shape, generator=torch.Generator().manual_seed(0)) * 0.3
    foggy = MPI(alpha, mpi.color, mpi.depths, mpi.camera, mpi.offset)
    o = mpi.offset
    torch.testing.assert_close(reference_ray_weights(alpha)[:, o:-o, o:-o], foggy.rendering_weights(mpi.camera),
                               atol=1e-6, rtol=1e-5)


def test_distortion_loss_is_the_pairwise_formula_and_prefers_one_surface():
    g = torch.Generator().manual_seed(1)
    w = torch.rand(7, 3, 4, generator=g) / 7
    d = w.shape[0]
    s = (torch.arange(d) + 0.5) / d
    pairs = (w[:, None] * w[None, :] * (s[:, None] - s[None, :]).abs()[..., None, None]).sum((0, 1))
    torch.testing.assert_close(distortion_loss(w), (pairs + (w**2).sum(0) / (3 * d)).mean())
    # The same opacity in one voxel costs less than spread over the ray, or split in two far apart.
    one, spread, split = torch.zeros(3, 8, 1, 1)
    one[4] = 1.0
    spread[:] = 1.0 / 8
    split[0] = split[7] = 0.5
    assert distortion_loss(one) < distortion_loss(spread) < distortion_loss(split)
    w.requires_grad_()
    distortion_loss(w).backward()
    assert torch.isfinite(w.grad).all()


def test_sample_color_loss_prefers_the_voxels_matching_the_photo():
    photo = torch.tensor([0.9, 0.1, 0.1]).view(3, 1, 1).expand(3, 2, 2)
    color = torch.zeros(3, 2, 2, 2)
    color[:, 0] = 0.5  # plane 0: a grey that mixes with plane 1 into the photo's colour
    color[:, 1] = photo
    seen = torch.ones(2, 2, dtype=torch.bool)
    on_match, mixed = torch.zeros(2, 2, 2), torch.zeros(2, 2, 2)
    on_match[1] = 1.0
    mixed[:] = 0.5
    assert sample_color_loss(on_match, color, photo, seen) == 0
    assert sample_color_loss(mixed, color, photo, seen) > 0
    seen[:] = False
    seen[0, 0] = True  # only the pixels the photo covers count
    one_pixel = float(((0.5 - photo[:, 0, 0]) ** 2).mean() / 2)
    assert sample_color_loss(mixed, color, photo, seen) == pytest.approx(one_pixel)


def test_fog_share_tells_crisp_surfaces_from_fog(tiny):
    mpi, cam = tiny.gt_volume, tiny.cameras[tiny.test]
    assert mpi.fog_share(cam) < 0.05
    foggy = MPI(torch.full(mpi.shape, 0.05).index_fill(0, torch.tensor([mpi.shape[0] - 1]), 1.0), mpi.color,
                mpi.depths, mpi.camera, mpi.offset)
    assert foggy.fog_share(cam) > 0.5
    psnrs, ssims, fogs = score_views(mpi, tiny, [tiny.test])
    name = tiny.names[tiny.test]
    assert list(psnrs) == [name] and 0 < ssims[name] <= 1 and fogs[name] == pytest.approx(mpi.fog_share(cam))


def test_fit_scores_ssim_and_fog_and_runs_every_prior_and_schedule(tiny):
    config = FitConfig(**{**FAST, "steps": 4, "levels": 2, "planes": 8, "distortion": 0.01, "sample_color": 0.1,
                          "c2f": "grid"})
    result = fit(tiny, None, config)
    name = tiny.names[tiny.test]
    assert set(result.heldout_ssim) == set(result.heldout_fog) == {name}
    assert 0 <= result.heldout_fog[name] <= 1 and -1 <= result.heldout_ssim[name] <= 1
    assert result.info["steps"] == 4 and np.isfinite(result.heldout_psnr[name])


def test_budget_used_is_steps_or_seconds_whichever_is_further():
    config = FitConfig(steps=100, time_limit=10)
    assert config.budget_used(50, 2.0) == 0.5 and config.budget_used(10, 8.0) == 0.8
    assert FitConfig(steps=100, time_limit=0).budget_used(25, 1e6) == 0.25  # no time limit: the steps decide


def test_learning_rates_fall_by_lr_decay_over_the_budget(tiny, fitted):
    # An MPI's rates are constant by default (-1); a decay to almost nothing leaves the fit near its start after
    # its first steps, so it renders the held-out view far worse than the constant rates' fit (`fitted`).
    from nvos.fit_grid import GridFitConfig

    assert FitConfig().learning_rate_decay() == LR_DECAY_MPI == 1.0
    assert GridFitConfig().learning_rate_decay() == 0.1 and FitConfig(lr_decay=0.5).learning_rate_decay() == 0.5
    frozen = fit(tiny, None, FitConfig(**{**FAST, "lr_decay": 1e-12}))
    name = tiny.names[tiny.test]
    assert frozen.heldout_psnr[name] < fitted.heldout_psnr[name] - 2


def test_cli_fit_runs_headless_and_writes_an_mpi(tmp_path, capsys):
    out = tmp_path / "m.npz"
    argv = ["fit", "synthetic:easy:tiny", "--planes", "8", "--steps", "3", "--levels", "1", "--views-per-step", "1",
            "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "held-out PSNR: view000" in text and str(out) in text
    assert text.startswith("fit budget: 3 steps or 300 s on cpu (change with --steps / --time-limit, 0: no limit)\n")
    mpi = MPI.load(out)
    assert mpi.shape[0] == 8 and mpi.camera.size == (36, 48)


def test_cli_fit_bad_scene_is_a_clear_error(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "missing"), "--no-progress"]) == 2
    assert "no such capture folder" in capsys.readouterr().err
    assert main(["fit", "synthetic:nope:tiny", "--no-progress"]) == 2
    assert "unknown synthetic preset 'nope'" in capsys.readouterr().err
    assert main(["fit", "synthetic:easy:tiny", "--planes", "1", "--no-progress"]) == 2
    assert "planes must be >= 2" in capsys.readouterr().err


def test_budget_is_chosen_by_the_device():
    assert FitConfig().time_limit == AUTO == -1
    assert auto_time_limit("cpu") == 300 and auto_time_limit("cuda") == 0 and auto_time_limit("cuda:1") == 0
    assert auto_time_limit("mps") == 300  # other devices: the CPU's budget
    assert resolve_budget(FitConfig()).time_limit == 300
    assert resolve_budget(FitConfig(device="cuda")).time_limit == 0  # the step count decides
    assert resolve_budget(FitConfig(time_limit=0)).time_limit == 0  # an explicit 0 is still no limit
    assert resolve_budget(FitConfig(device="cuda", time_limit=50)).time_limit == 50
    assert budget_line(FitConfig(steps=7)) == ("fit budget: 7 steps or 300 s on cpu (change with --steps / "
                                               "--time-limit, 0: no limit)")
    assert "3000 steps (no time limit) on cuda" in budget_line(FitConfig(device="cuda"))
    assert "(no time limit) on cpu" in budget_line(FitConfig(time_limit=0))
    FitConfig().check()


def test_fit_resolves_the_automatic_budget(fitted):
    assert fitted.info["time_limit"] == 300.0


@pytest.fixture(scope="module")
def prior_fits(tiny):
    """The module's fit without any prior on the reference rays (and without the coarser copies, which thin the fog
    themselves), and with each prior or schedule added: held-out (PSNR, fog share) by name (dev CPU: none 33.3 dB /
    0.127; distortion 0.003 30.6 / 0.099; per-sample colour 0.1 33.5 / 0.120; two levels by grid 33.3 / 0.120)."""
    changes = {"none": {}, "distortion": dict(distortion=0.003), "sample_color": dict(sample_color=0.1),
               "grid": dict(levels=2, c2f="grid")}
    name = tiny.names[tiny.test]
    out = {}
    for key, change in changes.items():
        r = fit(tiny, None, FitConfig(**{**FAST, "distortion": 0.0, "pyramid": 0, **change}))
        out[key] = (r.heldout_psnr[name], r.heldout_fog[name])
    return out


def test_distortion_prior_thins_the_fog(prior_fits):
    (_, fog_none), (psnr_d, fog_d) = prior_fits["none"], prior_fits["distortion"]
    assert fog_d < fog_none - 0.02, prior_fits
    assert psnr_d > MIN_HELDOUT_PSNR, prior_fits  # at a price in PSNR (2.7 dB at this weight), still a good fit


def test_sample_color_loss_thins_the_fog_without_costing_psnr(prior_fits):
    (psnr_none, fog_none), (psnr_c, fog_c) = prior_fits["none"], prior_fits["sample_color"]
    assert fog_c < fog_none and psnr_c > psnr_none - 0.5, prior_fits


def test_coarse_to_fine_by_grid_is_no_worse_than_one_level(prior_fits):
    # From the softer start (alpha <= 0.9) a coarse level adds nothing at this size (33.3 dB either way; from the
    # crisp 0.999 start it added 1.9 dB): the grid schedule must not cost PSNR or add fog.
    (psnr_none, fog_none), (psnr_g, fog_g) = prior_fits["none"], prior_fits["grid"]
    assert psnr_g > psnr_none - 0.5 and fog_g < fog_none + 0.01, prior_fits
