"""Post-processing: the energy, its exact reduction, and the graph cut on pipeline energies."""

import numpy as np
import pytest
import torch

import nvos_kernels as nk
from nvos import postprocess as pp
from nvos.metrics import mask_metrics
from nvos.scribbles import generate_scribbles
from nvos.select import SelectConfig, Selection, lift, select
from nvos.selection import Lifted
from nvos.synthetic import make_scene
from nvos_kernels.maxflow import grid_cut_energy


def energy(cost_fg, cost_bg, edges, labels):
    """E(y) with y = labels (True = fg): source = cost of bg, sink = cost of fg, sink side = bg."""
    return grid_cut_energy(cost_bg, cost_fg, edges, ~labels)


@pytest.fixture(scope="module")
def pipeline():
    scene = make_scene("occlusion", "tiny", seed=1)
    ref = scene.reference
    s = generate_scribbles(scene.object_mask(ref), 0, view=ref)
    sel = select(scene.gt_volume, s, scene.cameras[ref], SelectConfig(progress=False, postprocess=False, max_steps=100))
    return scene, sel, lift(scene.gt_volume, s, scene.cameras[ref])


def test_incident_weight_counts_every_edge_twice():
    edges = torch.rand(3, 3, 4, 5)
    w = pp.incident_weight(edges)
    used = edges.clone()
    used[0, -1] = used[1, :, -1] = used[2, :, :, -1] = 0
    assert torch.isclose(w.sum(), 2 * used.sum())
    assert torch.isclose(w[1, 2, 3], edges[0, 1, 2, 3] + edges[0, 0, 2, 3] + edges[1, 1, 2, 3] + edges[1, 1, 1, 3]
                         + edges[2, 1, 2, 3] + edges[2, 1, 2, 2])


@pytest.mark.parametrize("seed", range(4))
def test_reduced_solve_is_exact_on_random_energies(seed):
    g = torch.Generator().manual_seed(seed)
    shape = (5, 7, 9)
    cost_fg = torch.rand(shape, generator=g) * 2
    cost_bg = torch.rand(shape, generator=g) * 2
    cost_fg[:, :, :3] += 5  # a region decided by dominance, so the box is a real crop
    edges = torch.rand((3, *shape), generator=g) * 0.3
    fixed = torch.zeros(shape, dtype=torch.bool)
    fixed[0] = True
    labels, _, stats = pp.solve(cost_fg, cost_bg, edges, fixed)
    assert stats["undecided"] < stats["voxels"]
    # The same constrained energy by one full cut (fixed voxels made hard by a huge unary).
    hard = cost_fg + fixed * 1e4
    full = nk.maxflow_grid(cost_bg.contiguous(), hard.contiguous(), edges)
    assert not labels[fixed].any()
    assert energy(hard, cost_bg, edges, labels) == pytest.approx(full.flow, rel=1e-5)


@pytest.mark.parametrize("seed", range(4))
def test_scattered_undecided_voxels_are_cut_in_packed_groups_exactly(seed):
    g = torch.Generator().manual_seed(seed)
    shape = (9, 23, 31)
    edges = torch.rand((3, *shape), generator=g) * 0.3
    margin = (torch.rand(shape, generator=g) - 0.5) * 4  # mostly decided by dominance ...
    islands = torch.rand(shape, generator=g) < 0.04  # ... but for scattered islands of undecided voxels
    islands[2:5, 4:9, 6:8] = True  # and one larger group
    margin = torch.where(islands, margin * 0.05, margin + margin.sign() * 2)
    cost_fg, cost_bg = margin.clamp(min=0), (-margin).clamp(min=0)
    fixed = torch.zeros(shape, dtype=torch.bool)
    fixed[0, :3] = True
    labels, result, stats = pp.solve(cost_fg, cost_bg, edges, fixed)
    assert stats["groups"] > 10 and stats["packed_voxels"] < stats["voxels"] / 2, stats
    hard = cost_fg + fixed * 1e4
    full = nk.maxflow_grid(cost_bg.contiguous(), hard.contiguous(), edges)
    assert not labels[fixed].any()
    assert energy(hard, cost_bg, edges, labels) == pytest.approx(full.flow, rel=1e-5)


def test_shelves_place_every_group_box_inside_its_pack_without_overlap():
    rng = np.random.default_rng(3)
    extents = np.concatenate([np.zeros((1, 3), np.int64), rng.integers(1, 40, size=(60, 3))])
    extents[:, 0] = rng.integers(1, 70, size=61)
    groups = np.arange(1, 61)
    pack_of, place, shapes = pp._shelves(extents, groups)
    assert len(shapes) == len({int(np.ceil(np.log(max(e, 4)) / np.log(4) - 1e-9)) for e in extents[1:, 0]})
    painted = [np.zeros(shape, np.int64) for shape in shapes]
    for label in groups:
        (z, y, x), (d, h, w) = place[label], extents[label]
        pack = painted[pack_of[label]]
        assert d <= pack.shape[0] < 4 * max(d, 4) and y + h <= pack.shape[1] and x + w <= pack.shape[2]
        pack[z : z + d, y : y + h, x : x + w] += 1
    assert max(int(p.max()) for p in painted) == 1  # no two boxes share a cell
    assert sum(p.size for p in painted) < 8 * int(np.prod(extents[1:], axis=1).sum())  # padding stays bounded


def test_reduced_solve_is_exact_on_a_pipeline_energy(pipeline):
    scene, sel, lifted = pipeline
    p = sel.probability
    cost_fg, cost_bg, edges = pp._energy_terms(scene.gt_volume, lifted, 1 - p, p, pp.PostprocessConfig(), None)
    labels, _, stats = pp.solve(cost_fg, cost_bg, edges)
    full = nk.maxflow_grid(cost_bg.contiguous(), cost_fg.contiguous(), edges)
    assert energy(cost_fg, cost_bg, edges, labels) == pytest.approx(full.flow, rel=1e-5)
    assert stats["undecided"] < 0.2 * stats["voxels"]


def test_scribble_voxels_keep_their_labels(pipeline):
    scene, sel, lifted = pipeline
    labels = pp.refine(sel, lifted)
    assert labels[tuple(lifted.foreground.T)].float().mean() > 0.95
    assert (~labels[tuple(lifted.background.T)]).float().mean() > 0.95


def test_postprocessing_does_not_hurt_and_modes_run(pipeline):
    scene, sel, lifted = pipeline
    empty = scene.gt_volume.alpha < 1e-3
    cam = scene.cameras[scene.test]
    gt = scene.object_mask(scene.test)
    before = mask_metrics(sel.render(cam)[0], gt)["iou"]
    for config in (pp.PostprocessConfig(), pp.PostprocessConfig(downsample=2, planes=10)):
        labels = pp.refine(sel, lifted, config, empty)
        assert not labels[empty].any()
        after = mask_metrics(Selection(sel.volume, sel.probability, labels).render(cam)[0], gt)["iou"]
        assert after > before - 0.1
    baseline = pp.graph_cut_baseline(scene.gt_volume, lifted, fixed_bg=empty)
    assert baseline.shape == scene.gt_volume.shape and baseline.any() and not baseline[empty].any()


def test_pairwise_weights_follow_the_metric_spacing(pipeline):
    scene, _, _ = pipeline
    mpi = scene.gt_volume
    flat = type(mpi)(torch.full_like(mpi.alpha, 0.5), torch.full_like(mpi.color, 0.5), mpi.depths, mpi.camera,
                     mpi.offset)
    edges = pp.pairwise_edges(flat, pp.ibr_features(flat), smoothness=0.1, sigma=1.0)
    lateral = mpi.depths / np.sqrt(mpi.camera.K[0, 0] * mpi.camera.K[1, 1])  # a plane's pixel size z_d / f
    unit = np.median(lateral)
    # No contrast: in-plane weights are α · unit / (z_d / f): larger for near planes.
    assert torch.allclose(edges[2, :, 0, 0], torch.from_numpy(0.1 * unit / lateral).float(), rtol=1e-5)
    assert np.all(np.diff(edges[2, :, 0, 0].numpy()) < 0)


def test_fixed_background_holds_against_strong_foreground_unaries():
    # Voxels forced to background even where their unary strongly prefers foreground (an empty
    # voxel next to a foreground scribble): the hard gap must exceed the unary difference too.
    shape = (3, 4, 5)
    cost_fg = torch.zeros(shape)
    cost_bg = torch.full(shape, 0.3)  # weakly foreground: undecided, so the cut runs
    edges = torch.full((3, *shape), 0.1)
    fixed = torch.zeros(shape, dtype=torch.bool)
    fixed[1, 1:3, 1:4] = True
    cost_bg[fixed] = 11.0
    labels, result, stats = pp.solve(cost_fg, cost_bg, edges, fixed)
    assert result is not None and stats["undecided"] > 0
    assert not labels[fixed].any()


def test_connected_to_seeds_keeps_only_what_the_strokes_reach():
    from nvos.postprocess import connected_to_seeds

    labels = torch.zeros((6, 10, 12), dtype=torch.bool)
    labels[1:3, 2:5, 2:5] = True  # the object, holding the seed
    labels[3:5, 6:9, 8:11] = True  # a look-alike elsewhere, no stroke on it
    labels[2, 5, 5] = True  # a voxel touching the object's corner edge-wise only: dropped too
    seeds = torch.tensor([[1, 3, 3], [0, 0, 0]])  # one inside the object, one on an unselected voxel
    kept = connected_to_seeds(labels, seeds)
    assert kept[1:3, 2:5, 2:5].all() and int(kept.sum()) == 18
    assert not connected_to_seeds(labels, torch.tensor([[0, 0, 0]])).any()
    assert not connected_to_seeds(torch.zeros_like(labels), seeds).any()


def test_connectivity_through_solid_voxels_only_is_not_fooled_by_fog():
    """A fitted volume's faint fog between two objects joins them voxel by voxel; joining only through
    voxels of real opacity keeps the stroked object, with the fog right around it."""
    from nvos.postprocess import connected_to_seeds

    alpha = torch.zeros((6, 10, 16))
    alpha[1:4, 2:6, 1:5] = 0.8  # the stroked object
    alpha[1:4, 2:6, 11:15] = 0.8  # another object
    alpha[2, 3, 5:11] = 0.03  # fog between them
    labels = alpha > 0
    seeds = torch.tensor([[2, 3, 2]])
    assert int(connected_to_seeds(labels, seeds).sum()) == int(labels.sum())  # through the fog: both objects
    solid = alpha >= 0.1
    for grow, fog_kept in ((0, 0), (2, 2)):
        kept = connected_to_seeds(labels, seeds, solid, grow)
        assert kept[1:4, 2:6, 1:5].all() and not kept[:, :, 11:].any()
        assert int(kept[2, 3, 5:11].sum()) == fog_kept  # fog voxels within `grow` steps of the object stay
    # a seed on fog alone: the plain rule
    assert torch.equal(connected_to_seeds(labels, torch.tensor([[2, 3, 7]]), solid, 2), labels)


def _two_blocks(pipeline):
    """The pipeline's MPI emptied but for two touching blocks on one plane: dark on the left, white on the right."""
    scene, _, _ = pipeline
    mpi = scene.gt_volume
    d, h, w = mpi.shape
    alpha, color = torch.zeros_like(mpi.alpha), torch.zeros_like(mpi.color)
    plane, rows = d // 2, slice(h // 4, 3 * h // 4)
    alpha[plane, rows, 2 : w - 2] = 1.0
    color[:3, plane, rows, 2 : w // 2] = 0.1
    color[:3, plane, rows, w // 2 : w - 2] = 1.0
    volume = type(mpi)(alpha, color, mpi.depths, mpi.camera, mpi.offset)
    seed = torch.tensor([[plane, h // 2, w // 2 - 3]])
    lifted = Lifted(seed, torch.zeros((0, 3), dtype=torch.long))
    return volume, lifted, (plane, h // 2, w // 2 - 2), (plane, h // 2, w // 2 + 1)


def test_contrast_falloff_fades_the_seed_pull_across_a_colour_edge_only(pipeline):
    volume, lifted, dark, white = _two_blocks(pipeline)
    beta = 0.5
    plain_fg, _, _ = pp.EnergyTerms(volume, pp.PostprocessConfig(contrast_falloff=0.0)).pulls(lifted)
    faded_fg, faded_bg, _ = pp.EnergyTerms(volume, pp.PostprocessConfig(contrast_falloff=beta)).pulls(lifted)
    assert not faded_bg.any()  # no background strokes: no pull towards background
    step = float(np.sqrt(3) * 0.9)  # the only change on the way: dark -> white, 0.9 in each channel
    assert faded_fg[dark] == pytest.approx(float(plain_fg[dark]), rel=1e-5)
    assert faded_fg[white] == pytest.approx(float(plain_fg[white]) * np.exp(-step / beta), rel=1e-4)


def test_contrast_falloff_keeps_the_seed_from_spilling_onto_a_neighbour_of_another_colour(pipeline):
    """An undecided classifier (P = 0.3 everywhere): the paper's seed term makes the white block, a few voxels
    from the stroke, foreground; faded by the colour edge it stays background and the dark block is kept."""
    volume, lifted, dark, white = _two_blocks(pipeline)
    p = torch.where(volume.alpha > 0, 0.3, 0.0)
    empty = volume.alpha < 1e-3
    labels = {beta: pp._minimise(pp.EnergyTerms(volume, pp.PostprocessConfig(contrast_falloff=beta)), lifted,
                                 1 - p, p, p, empty, {}) for beta in (0.0, 0.5)}
    assert labels[0.0][dark] and labels[0.0][white]
    assert labels[0.5][dark] and not labels[0.5][white]


def test_pull_min_alpha_stops_the_pull_at_empty_space(pipeline):
    """Two blocks of one colour with an empty column between them: the colour-stopped pull reaches the far block
    through the empty voxels (their alpha change, twice) when ``pull_min_alpha`` is 0; with the default it does
    not cross them at all, and nothing changes on the seed's own block."""
    volume, lifted, near, _ = _two_blocks(pipeline)
    plane, row, gap = near[0], near[1], volume.shape[2] // 2
    alpha, color = volume.alpha.clone(), volume.color.clone()
    color[:3, plane] = 0.1  # one colour: only the gap's alpha stops the pull
    alpha[plane, :, gap : gap + 2] = 0.0
    volume = type(volume)(alpha, color, volume.depths, volume.camera, volume.offset)
    far = (plane, row, gap + 3)
    through, _, _ = pp.EnergyTerms(volume, pp.PostprocessConfig(pull_min_alpha=0.0)).pulls(lifted)
    stopped, _, _ = pp.EnergyTerms(volume, pp.PostprocessConfig()).pulls(lifted)
    assert float(through[far]) > 0 and float(stopped[far]) == 0
    assert float(stopped[near]) == pytest.approx(float(through[near]), rel=1e-5)
    with pytest.raises(ValueError, match="pull_min_alpha must be >= 0"):
        pp.PostprocessConfig(pull_min_alpha=-1.0)


def test_energy_terms_continue_a_kinds_contrast_when_its_strokes_only_grew(pipeline):
    """A correction adds a stroke voxel: the kept terms continue from the earlier field and give the fresh pulls."""
    volume, lifted, dark, white = _two_blocks(pipeline)
    grown = Lifted(torch.cat([lifted.foreground, torch.tensor([white])]), lifted.background)
    config = pp.PostprocessConfig(contrast_falloff=0.5)
    kept = pp.EnergyTerms(volume, config)
    before, _, _ = kept.pulls(lifted)
    after, _, _ = kept.pulls(grown)
    fresh, _, _ = pp.EnergyTerms(volume, config).pulls(grown)
    assert float(after[white]) == pytest.approx(1.0) and float(before[white]) < 0.1
    torch.testing.assert_close(after, fresh, atol=0.01, rtol=0.01)


@pytest.mark.parametrize("field, value, rule", [
    ("contrast_falloff", -1.0, ">= 0"), ("w2", float("nan"), ">= 0"), ("falloff", 0.0, "> 0"), ("sigma", -1.0, "> 0"),
    ("downsample", 0, "> 0"),
])
def test_postprocess_config_rejects_bad_weights_by_name(field, value, rule):
    with pytest.raises(ValueError, match=rf"PostprocessConfig\.{field} must be {rule}, got"):
        pp.PostprocessConfig(**{field: value})


def _planes_lifted(volume, plane: int) -> Lifted:
    """Foreground stroke voxels on one plane's middle rows, background ones in a corner of the nearest plane."""
    _, h, w = volume.shape
    fg = torch.tensor([[plane, h // 2, x] for x in range(w // 3, 2 * w // 3)])
    bg = torch.tensor([[0, 0, x] for x in range(3)])
    return Lifted(fg, bg)


def test_depth_prior_ramps_from_the_strokes_depths_to_its_range():
    volume = make_scene("easy", "tiny").gt_volume  # an MPI: its voxels' depths are its planes'
    z = torch.from_numpy(volume.depths).float()
    plane = len(z) // 3
    terms = pp.EnergyTerms(volume, pp.PostprocessConfig(depth_range=1.0))
    ramp = terms.beyond_depths(_planes_lifted(volume, plane).foreground).flatten()
    assert ramp.shape == z.shape and ramp[plane] == 0
    want = ((z / z[plane] - 1).clamp(min=0) + (z[plane] / z - 1).clamp(min=0)).clamp(max=1)
    torch.testing.assert_close(ramp, want)
    assert ramp[-1] == 1  # the far plane is more than twice as deep as the strokes
    assert torch.equal(volume.voxel_depths(volume.camera).flatten(), z)


def test_depth_prior_leaves_out_what_lies_far_behind_the_strokes_until_a_stroke_reaches_it():
    """A classifier that says "probably foreground" everywhere (P = 0.8): without the prior the cut keeps the planes
    far behind the foreground strokes, with it they go to background, and a foreground stroke there brings them
    back (the strokes' depths span them)."""
    volume = make_scene("easy", "tiny").gt_volume
    near = _planes_lifted(volume, len(volume.depths) // 3)
    far = torch.from_numpy(volume.depths >= 2.2 * volume.depths[len(volume.depths) // 3])
    behind = _planes_lifted(volume, len(volume.depths) - 1)
    reached = Lifted(torch.cat([near.foreground, behind.foreground]), near.background)
    p = torch.full(volume.shape, 0.8)

    def cut(weight, lifted):
        config = pp.PostprocessConfig(depth_prior=weight, contrast_falloff=0.0)
        cost_fg, cost_bg, edges = pp.EnergyTerms(volume, config).costs(lifted, 1 - p, p)
        return pp.solve(cost_fg, cost_bg, edges)[0]

    assert cut(0.0, near)[far].float().mean() > 0.95
    with_prior = cut(1.0, near)
    assert with_prior[far].float().mean() < 0.05 and with_prior[tuple(near.foreground.T)].all()
    assert cut(1.0, reached)[far].float().mean() > 0.95


def test_depth_prior_is_by_volume_and_validated():
    mpi = make_scene("easy", "tiny").gt_volume
    assert pp.depth_prior(pp.PostprocessConfig(), mpi) == pp.DEPTH_PRIOR_MPI
    assert pp.depth_prior(pp.PostprocessConfig(depth_prior=0.3), mpi) == 0.3
    assert pp.depth_prior(pp.PostprocessConfig.paper(), mpi) == 0.0
    with pytest.raises(ValueError, match="depth_prior"):
        pp.PostprocessConfig(depth_prior=-0.5)
    with pytest.raises(ValueError, match="depth_range"):
        pp.PostprocessConfig(depth_range=0.0)
