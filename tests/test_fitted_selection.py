"""Selections on a volume fitted from the photos (the only kind a user has), not the exact one.

A tiny synthetic capture (easy/tiny: 36×48, 20 views) fitted in ~2 s (24 planes, 60 steps):
measured on the 2-core CPU, test-view IoU with the generated scribbles — the paper's pipeline
(first-surface lift, no refinement) 0.745, the rendering-weight lift 0.938, with the multi-view
refinement 0.938; the exact MPI 0.971. Outline strokes: 0.585 / 0.862 / 0.877 (exact 0.944).
The bounds below leave ~0.04 of slack and fail for the paper's lift. The fit is one without the coarser copies
(``pyramid=0``): the foggy fit the lift was made for. With the default copies the fit is crisp enough that the
paper's rule lands within 2 planes for 79 % of the stroke pixels (0 % here) and its pipeline scores 0.871.
"""

import functools
import importlib
from dataclasses import replace

import numpy as np
import pytest
import torch

from nvos import SelectConfig, generate_scribbles, lift, mask_metrics, select
from nvos.fit import FitConfig, fit
from nvos.multiview import multiview_votes, plane_cut, refine_mask, refinement_photos
from nvos.postprocess import PostprocessConfig
from nvos.scribbles import Scribbles
from nvos.select import refine_agreement, refine_removal, refine_rounds, unseen_probability
from nvos.synthetic import make_scene

FAST = dict(planes=24, steps=60, views_per_step=2, lr_alpha=0.3, lr_color=0.15, levels=1, progress=False,
            eval_every=0)
MIN_FITTED_IOU = {"generated": 0.90, "outline": 0.83}


@pytest.fixture(scope="module")
def scene():
    return make_scene("easy", "tiny")


@pytest.fixture(scope="module")
def fitted(scene):
    return fit(scene, None, FitConfig(**FAST, pyramid=0)).volume


def photos(scene):
    return [(scene.cameras[v], scene.images[v]) for v in range(len(scene)) if v != scene.test]


def test_iou(scene, mpi, scribbles, config, postprocess_config=None):
    mask, _ = select(mpi, scribbles, scene.cameras[scene.reference], config, photos=photos(scene),
                     postprocess_config=postprocess_config).render(scene.cameras[scene.test])
    return mask_metrics(mask, scene.object_mask(scene.test))["iou"]


test_iou.__test__ = False  # a helper, not a test


@pytest.mark.parametrize("style", sorted(MIN_FITTED_IOU))
def test_selection_on_a_fitted_volume_holds_where_the_papers_lift_fails(scene, fitted, style):
    strokes = generate_scribbles(scene.object_mask(scene.reference), 0, view=scene.reference, style=style)
    ours = test_iou(scene, fitted, strokes, SelectConfig(progress=False))
    paper = test_iou(scene, fitted, strokes, SelectConfig(lift="first-surface", refine_views=0, progress=False))
    assert ours >= MIN_FITTED_IOU[style], (style, ours)
    assert paper < MIN_FITTED_IOU[style] - 0.05, (style, paper)  # the fitted volume defeats the paper's rule


def test_weight_lift_lands_on_the_surface_of_a_fitted_volume(scene, fitted):
    """Foreground strokes go to the plane of the exact MPI's surface (±2 planes), not behind it."""
    ref = scene.reference
    strokes = generate_scribbles(scene.object_mask(ref), 0, view=ref)
    exact = scene.gt_volume
    truth = exact.first_surface(scene.cameras[ref]).cpu()  # the exact volume is opaque: its rule is right
    depth_of = {}
    for rule in ("weight", "first-surface"):
        fg = lift(fitted, strokes, scene.cameras[ref], rule=rule).foreground.cpu()
        d, y, x = fg.T
        o = fitted.offset
        depth_of[rule] = (d - truth[y - o, x - o]).abs()
    assert exact.shape[0] == fitted.shape[0]  # same planes: depths compare one to one
    assert (depth_of["weight"] <= 2).float().mean() >= 0.8
    assert (depth_of["first-surface"] <= 2).float().mean() < 0.5


def test_rendering_weights_sum_to_the_opacity_and_splat_is_renders_adjoint(scene):
    mpi = scene.gt_volume
    torch.manual_seed(0)
    for camera in (scene.cameras[scene.reference], scene.cameras[scene.test]):
        weights = mpi.rendering_weights(camera)
        _, opacity = mpi.render(camera)
        assert torch.allclose(weights.sum(0), opacity, atol=1e-5)
        assert float(weights.min()) >= -1e-6
        pixels, values = torch.rand(2, *camera.size), torch.rand(2, *mpi.shape)
        image, _ = mpi.render(camera, values)
        lhs, rhs = float((mpi.splat(camera, pixels) * values).sum()), float((image * pixels).sum())
        assert lhs == pytest.approx(rhs, rel=1e-4)


@pytest.mark.parametrize("prior", [0.0, 3.0])
def test_refine_mask_keeps_the_strokes_and_follows_the_photo(prior):
    """A blob on a two-colour photo: rendered masks a little too small or too large snap to the blob."""
    h, w = 60, 80
    yy, xx = np.mgrid[:h, :w]
    r2 = (yy - 30) ** 2 + (xx - 40) ** 2
    blob = r2 < 15**2
    image = np.where(blob[..., None], [0.9, 0.2, 0.1], [0.1, 0.3, 0.8]).astype(np.float32)
    image += np.random.default_rng(0).normal(0, 0.03, image.shape).astype(np.float32)

    def iou(a, b):
        return (a & b).sum() / (a | b).sum()

    # Too large by 2 px (the definite core, eroded by 3 px, stays inside the blob) and too small by 4 px:
    # with the rendered mask kept in the energy too (prior 3: up to 12 nats), the colours overrule it.
    refine = functools.partial(refine_mask, band=0.15, core=0.05, iterations=5, prior=prior, cut=plane_cut("cpu"))
    for radius in (17, 11):
        rendered = (r2 < radius**2).astype(np.float32)
        refined = refine(image, rendered, None)
        assert iou(refined, blob) > 0.95 > iou(rendered > 0.5, blob), radius
        coarse = refine(image, rendered, None, size=40)  # at 40x30
        assert coarse.shape == blob.shape and iou(coarse, blob) > 0.9, radius
    strokes = Scribbles(np.zeros((h, w), bool), np.zeros((h, w), bool))
    strokes.negative[30, 40] = True  # a definite background stroke inside the blob stays background
    assert not refine(image, (r2 < 17**2).astype(np.float32), strokes)[30, 40]
    assert not refine(image, np.zeros((h, w), np.float32), None).any()


def test_refinement_prior_keeps_the_rendered_mask_where_colours_do_not_tell():
    """An object of the backdrop's own two-colour texture (camouflage): OpenCV's GrabCut, which uses the rendered
    mask only to start, cuts along the texture's edges and loses a third of the object; with the rendered mask
    in the energy (prior 1) the refinement keeps it."""
    h, w = 60, 80
    yy, xx = np.mgrid[:h, :w]
    r = np.sqrt((yy - 30) ** 2 + (xx - 40) ** 2)
    blob = r < 15
    rng = np.random.default_rng(0)
    image = np.where((rng.random((h, w)) < 0.5)[..., None], [0.6, 0.5, 0.3], [0.3, 0.4, 0.2]).astype(np.float32)
    image += rng.normal(0, 0.03, image.shape).astype(np.float32)
    rendered = np.clip(15.5 - r, 0, 1).astype(np.float32)

    def iou(prior):
        refined = refine_mask(image, rendered, None, 0.15, 0.05, 5, prior=prior, cut=plane_cut("cpu"))
        return (refined & blob).sum() / (refined | blob).sum()

    grabcut, kept = iou(0.0), iou(1.0)
    assert kept > 0.85 and kept > grabcut + 0.1, (grabcut, kept)
    # flat colours make peaked mixtures (a density above 1: a negative −log); the cut still gets costs >= 0
    flat = np.where(blob[..., None], [0.8, 0.3, 0.2], [0.05, 0.05, 0.05]).astype(np.float32)
    refined = refine_mask(flat, (r < 17).astype(np.float32), None, 0.15, 0.05, 5, prior=1.0, cut=plane_cut("cpu"))
    assert np.array_equal(refined, blob)
    with pytest.raises(ValueError, match="graph cut"):
        refine_mask(image, rendered, None, 0.15, 0.05, 5, prior=1.0)


def test_votes_are_shares_of_rendering_weight(scene):
    """Every voxel's vote lies in [0, 1]; the selection's own voxels, refined in views that see them, vote fg."""
    mpi = scene.gt_volume
    labels = torch.from_numpy(scene.gt_voxel_ids == scene.target)
    views = refinement_photos(photos(scene), scene.cameras[scene.reference], 4)
    assert views[0][0] is scene.cameras[scene.reference]
    vote, weight, refined = multiview_votes(mpi, labels, views, None)
    assert len(refined) == 4 and float(vote.min()) >= 0 and float(vote.max()) <= 1 + 1e-6
    seen = labels & (weight > 0.5)
    assert float(vote[seen].mean()) > 0.8


def test_a_view_whose_refinement_overturns_the_selection_keeps_its_rendered_mask(scene, monkeypatch):
    import nvos.multiview as mv

    mpi = scene.gt_volume
    labels = torch.from_numpy(scene.gt_voxel_ids == scene.target)
    views = refinement_photos(photos(scene), scene.cameras[scene.reference], 3)
    monkeypatch.setattr(mv, "refine_mask", lambda image, mask, *a, **k: np.zeros(mask.shape, bool))  # overturns all
    seen = labels & (multiview_votes(mpi, labels, views, None)[1] > 0.5)
    overturned, _, _ = multiview_votes(mpi, labels, views, None, agreement=0.0)
    guarded, _, _ = multiview_votes(mpi, labels, views, None, agreement=0.7)
    assert float(overturned[seen].max()) == 0
    assert float(guarded[seen].mean()) > 0.8


def test_a_refinement_that_only_adds_keeps_what_it_removes_unless_a_background_stroke_covers_it(scene, monkeypatch):
    """``removal`` weighs the pixels a view's refinement takes away from its rendered mask: at 1 they vote
    background, at 0 foreground (the refinement only adds), at 0.5 half; under a background stroke they vote
    background at any weight. What the refinement adds votes foreground at every weight."""
    import nvos.multiview as mv

    mpi = scene.gt_volume
    labels = torch.from_numpy(scene.gt_voxel_ids == scene.target)
    views = refinement_photos(photos(scene), scene.cameras[scene.reference], 1)
    camera = views[0][0]
    rendered = mpi.operator(camera).render(labels.float()[None])[0].numpy() >= 0.5
    half = np.zeros_like(rendered)
    half[:, : rendered.shape[1] // 2] = True
    added = ~rendered & ~half  # the refined mask: the right half of the view, the rendered mask's left part removed
    monkeypatch.setattr(mv, "refine_mask", lambda image, mask, *a, **k: ~half)
    votes = {r: multiview_votes(mpi, labels, views, None, removal=r)[2][0] for r in (0.0, 0.5, 1.0)}
    for r, vote in votes.items():
        assert np.all(vote[rendered & half] == 1 - r) and np.all(vote[~half] == 1) and np.all(vote[added] == 1)
    negative = rendered & half & (np.arange(rendered.shape[0])[:, None] % 2 == 0)
    stroked = multiview_votes(mpi, labels, views, [(camera, Scribbles(np.zeros_like(negative), negative))],
                              removal=0.0)[2][0]
    assert (rendered & half).any() and negative.any()
    assert np.all(stroked[negative] == 0) and np.all(stroked[rendered & half & ~negative] == 1)


def test_voxels_no_refinement_view_sees_keep_what_the_cut_and_the_connectivity_decided(scene, fitted, monkeypatch):
    """A classifier that calls every voxel foreground, then views that see nothing (no evidence that it can be
    trusted): the selection stays the one the graph cut and the connectivity through solid voxels left. Before, the
    voxels no view saw went back to the classifier's probability and came back through the fog (a strip of the
    backdrop at a held-out view's edge)."""
    sel = importlib.import_module("nvos.select")  # the module, which ``nvos.select`` the function shadows
    monkeypatch.setattr(sel, "predict", lambda net, features, rows, **k: torch.full((len(rows),), 0.9))

    def unseen(volume, labels, views, *args, **kwargs):  # no view sees any voxel
        nothing = torch.zeros(volume.shape)
        return nothing, nothing, [np.zeros((c.height, c.width), np.float32) for c, _ in views]

    monkeypatch.setattr(sel, "multiview_votes", unseen)
    strokes = generate_scribbles(scene.object_mask(scene.reference), 0, view=scene.reference)
    camera = scene.cameras[scene.reference]
    config = SelectConfig(position_reach=0, progress=False)
    cut = select(fitted, strokes, camera, replace(config, refine_views=0), photos=photos(scene)).labels
    refined = select(fitted, strokes, camera, config, photos=photos(scene)).labels
    assert 0 < int(cut.sum()) < 0.5 * int((fitted.alpha >= 1e-3).sum())  # the cut and connectivity removed the rest
    # the second cut, its unary the first's labels, moves a few boundary voxels (55 of 945 here; 13,838 before)
    assert int((refined & ~cut).sum()) <= 0.1 * int(cut.sum()), (int(cut.sum()), int((refined & ~cut).sum()))


def test_what_no_view_sees_keeps_the_classifier_only_where_it_agrees_with_the_views():
    probability = torch.tensor([0.9, 0.8, 0.2, 0.1, 0.9, 0.3])
    labels = torch.tensor([True, False, False, False, False, True])  # what the cut and the connectivity kept
    seen = torch.tensor([True, True, True, True, False, False])
    agreeing = torch.tensor([1.0, 1.0, 0.0, 0.0, 0.0, 0.0])  # the views' foreground is the classifier's
    unseen, trust = unseen_probability(probability, labels, agreeing, seen)
    assert trust == 1.0 and torch.equal(unseen, probability)
    disagreeing = torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # the views keep one of its two (IoU ½)
    unseen, trust = unseen_probability(probability, labels, disagreeing, seen)
    assert trust == 0.5 and torch.equal(unseen, probability)  # trusted at ½
    contradicting = torch.tensor([0.0, 0.0, 1.0, 1.0, 0.0, 0.0])
    unseen, trust = unseen_probability(probability, labels, contradicting, seen)
    assert trust == 0.0 and torch.equal(unseen, labels.float())
    assert unseen_probability(probability, labels, agreeing, torch.zeros(6, dtype=torch.bool))[1] == 0.0  # no views
    # SelectConfig.classifier_trust moves the threshold: 0 keeps the classifier always, above 1 never
    assert torch.equal(unseen_probability(probability, labels, contradicting, seen, 0.0)[0], probability)
    assert torch.equal(unseen_probability(probability, labels, agreeing, seen, 1.01)[0], labels.float())
    with pytest.raises(ValueError, match="classifier_trust"):
        SelectConfig(classifier_trust=-0.1)


def test_far_field_prior_drops_voxels_far_from_the_foreground_strokes(scene):
    from nvos.postprocess import PostprocessConfig, refine
    from nvos.selection import Selection

    mpi = scene.gt_volume
    strokes = generate_scribbles(scene.object_mask(scene.reference), 0, view=scene.reference)
    lifted = lift(mpi, strokes, scene.cameras[scene.reference])
    occupied = mpi.alpha >= 1e-3
    everything = Selection(mpi, occupied.float(), occupied, {})  # a classifier that calls every voxel foreground
    plain = refine(everything, lifted, PostprocessConfig(), ~occupied)
    far = refine(everything, lifted, PostprocessConfig(far=1.0), ~occupied)
    target = torch.from_numpy(scene.gt_voxel_ids == scene.target)
    assert int(far.sum()) < int(plain.sum())
    kept_object = float((far & target).sum() / (plain & target).sum())
    kept_rest = float((far & ~target).sum() / (plain & ~target).sum())
    assert kept_rest < 0.5 * kept_object, (kept_object, kept_rest)  # what is far from the strokes goes first


def test_select_refines_with_the_nearest_photos_and_says_so(scene, fitted):
    strokes = generate_scribbles(scene.object_mask(scene.reference), 0, view=scene.reference)
    camera = scene.cameras[scene.reference]
    chosen = refinement_photos(photos(scene), camera, 3)
    distances = [float(np.linalg.norm(c.center - camera.center)) for c, _ in chosen]
    assert distances == sorted(distances) and distances[0] == 0  # the scribbled view first, then the nearest
    refined = select(fitted, strokes, camera, SelectConfig(refine_views=3, progress=False), photos=photos(scene))
    assert refined.info["multiview"]["views"] == 3 and "multiview" in refined.info["timings"]
    plain = select(fitted, strokes, camera, SelectConfig(progress=False))  # no photos: no refinement
    assert "multiview" not in plain.info and "multiview" not in plain.info["timings"]


def test_a_grid_refines_with_views_spread_around_the_object():
    """Farthest-point sampling of the camera centres: after the stroked view, each view is the one farthest from
    every view chosen so far; a grid (any viewpoint) selects with such views, an MPI with the nearest."""
    orbit = make_scene("orbit", "tiny")
    views = orbit.photos(without=orbit.test)
    centres = np.stack([c.center for c, _ in views])
    stroked = orbit.cameras[orbit.reference]
    chosen = refinement_photos(views, stroked, 4, spread=True)
    assert len(chosen) == 4 and chosen[0][0].same_as(stroked)
    for k in range(1, 4):
        gap = np.min(np.linalg.norm(centres[:, None] - np.stack([c.center for c, _ in chosen[:k]])[None], axis=2), 1)
        assert np.linalg.norm(chosen[k][0].center - centres, axis=1).min() == 0
        assert float(np.min(np.linalg.norm(chosen[k][0].center - np.stack([c.center for c, _ in chosen[:k]]), axis=1))
                     ) == pytest.approx(gap.max())
    nearest = refinement_photos(views, stroked, 4)
    assert max(np.linalg.norm(c.center - stroked.center) for c, _ in nearest) < \
        max(np.linalg.norm(c.center - stroked.center) for c, _ in chosen)
    easy = make_scene("easy", "tiny").gt_volume
    assert orbit.gt_volume.any_viewpoint and not easy.any_viewpoint
    # the agreement guard by volume: freer with views all around (a grid) than with the nearest (an MPI)
    assert (refine_agreement(SelectConfig(), orbit.gt_volume), refine_agreement(SelectConfig(), easy)) == (0.5, 0.7)
    assert refine_agreement(SelectConfig(refine_agreement=0.3), orbit.gt_volume) == 0.3
    # the refinement's removals by volume: kept in an MPI (refined in views near the stroked one), voted in a grid
    assert (refine_removal(SelectConfig(), orbit.gt_volume), refine_removal(SelectConfig(), easy)) == (1.0, 0.0)
    assert refine_removal(SelectConfig(refine_removal=0.5), easy) == 0.5
    # the refinement's rounds by volume: one in an MPI, three in a grid (whose far views each round reaches further)
    assert (refine_rounds(SelectConfig(), orbit.gt_volume), refine_rounds(SelectConfig(), easy)) == (3, 1)
    assert refine_rounds(SelectConfig(refine_rounds=2), easy) == 2


@pytest.mark.parametrize("preset", ["occlusion", "camouflage"])
def test_fog_between_objects_does_not_carry_the_selection(preset):
    """The exact volume with the faint fog a fit leaves in empty space (α = 0.02 everywhere): one short stroke
    of each kind. Joined through the fog, the classifier's guess spreads to the other objects (measured: test
    IoU 0.31 / 0.40); joined only through voxels of α ≥ 0.1 or 0.3 (the default in an MPI), the stroked object alone
    (0.91 / 0.93 with either). Measured with the
    paper's positional encoding, one MLP on every feature and without the depth prior, kept here: the subject is the
    connectivity (the MPI's 6 / 6 gives 0.32 / 0.84 on ``camouflage``; the depth prior alone keeps the guess off the
    backdrop there: 0.99; the colour answering far from the strokes, ``position_reach`` 1, 0.91 through the fog on
    ``occlusion``)."""
    from nvos.volumes import MPI

    scene = make_scene(preset, "tiny")
    gt = scene.gt_volume
    foggy = MPI(torch.where(gt.alpha < 1e-3, torch.full_like(gt.alpha, 0.02), gt.alpha), gt.color, gt.depths,
                gt.camera, gt.offset)
    strokes = generate_scribbles(scene.object_mask(scene.reference), 0, view=scene.reference, style="sparse")
    no_prior = PostprocessConfig(depth_prior=0.0)
    paper = dict(progress=False, frequencies="8,10", position_reach=0.0)
    through_fog = test_iou(scene, foggy, strokes, SelectConfig(**paper, connected_alpha=0.0), no_prior)
    solid = test_iou(scene, foggy, strokes, SelectConfig(**paper), no_prior)
    assert through_fog < 0.5 and solid >= 0.85, (through_fog, solid)


def test_each_refinement_round_starts_from_the_last_rounds_selection(scene, fitted, monkeypatch):
    """``refine_rounds`` 2: the second round renders the selection the first round (votes, second cut) left, and what
    no view sees keeps the first round's label; progress counts every stage of every round."""
    sel = importlib.import_module("nvos.select")
    real, given = sel.multiview_votes, []

    def recording(volume, labels, *args, **kwargs):
        given.append(labels.clone())
        return real(volume, labels, *args, **kwargs)

    monkeypatch.setattr(sel, "multiview_votes", recording)
    strokes = generate_scribbles(scene.object_mask(scene.reference), 0, view=scene.reference)
    camera, config = scene.cameras[scene.reference], SelectConfig(position_reach=0, progress=False)
    once = select(fitted, strokes, camera, config, photos=photos(scene))
    calls = []
    twice = select(fitted, strokes, camera, replace(config, refine_rounds=2), photos=photos(scene),
                   on_stage=lambda name, done, total: calls.append((name, done, total)))
    assert len(given) == 3 and torch.equal(given[1], given[0])  # the same first round
    assert torch.equal(given[2], once.labels)  # the second round refines what the first gave
    assert twice.info["multiview"]["rounds"] == 2
    assert [n for n, _, _ in calls].count("multiview") == 2 and calls[-1][1] == calls[-1][2] == len(calls)
    for wrong in (0, -2):
        with pytest.raises(ValueError, match="refine_rounds"):
            SelectConfig(refine_rounds=wrong)
