"""The selection pipeline on tiny synthetic scenes."""

import numpy as np
import pytest
import torch

from nvos.camera import Camera
from nvos.classifier import train_classifier
from nvos.features import VoxelFeatures, parse_features, parse_frequencies, positional_encoding
from nvos.metrics import mask_metrics
from nvos.scribbles import Scribbles, generate_scribbles
from nvos.select import LIFT_RULES, SelectConfig, Selection, Selector, lift, select
from nvos.synthetic import make_scene
from nvos.volumes import flat_indices

FAST = SelectConfig(backend="torch", progress=False, max_steps=200)


@pytest.fixture(scope="module")
def scene():
    return make_scene("easy", "small", seed=0)


@pytest.fixture(scope="module")
def scribbles(scene):
    return generate_scribbles(scene.object_mask(scene.reference), seed=0, view=scene.reference)


def test_positional_encoding_dims_and_values():
    p = torch.tensor([[0.25, 0.5]])
    e = positional_encoding(p, 10)
    assert e.shape == (1, 40)
    assert torch.allclose(e[0, :2], torch.tensor([np.sin(np.pi / 4), np.cos(np.pi / 4)]).float())


def test_feature_layout(scene):
    f = VoxelFeatures(scene.gt_volume, ("ibr", "xyz"))
    assert scene.gt_volume.position_frequencies == (6, 6) and f.dim == 4 + 2 * 6 + 4 * 6  # z; x and y
    idx = torch.tensor([[3, 5, 7]])
    x = f.at(idx)
    assert x.shape == (1, f.dim)
    assert x[0, 0] == scene.gt_volume.alpha[3, 5, 7] and torch.equal(x[0, 1:4], scene.gt_volume.color[:, 3, 5, 7])
    d, h, w = scene.gt_volume.shape
    assert torch.equal(f.flat(torch.tensor([(3 * h + 5) * w + 7])), x)
    assert parse_features("xyz, IBR") == ("ibr", "xyz")
    with pytest.raises(ValueError, match="unknown feature"):
        parse_features("ibr,rgb")
    with pytest.raises(ValueError, match="needs the multi-view feature volume"):
        VoxelFeatures(scene.gt_volume, ("mvs",))


def test_positional_frequencies_per_selection(scene):
    """``SelectConfig.frequencies`` replaces the volume's frequency counts: the encoding is the same function with
    fewer terms (its lowest frequencies first), and a malformed value names what is expected."""
    volume = scene.gt_volume
    idx = torch.tensor([[3, 5, 7], [10, 20, 30]])
    full = VoxelFeatures(volume, ("xyz",), frequencies=(8, 10))
    fewer = VoxelFeatures(volume, ("xyz",), frequencies=(4, 5))
    assert (full.dim, fewer.dim) == (2 * 8 + 4 * 10, 2 * 4 + 4 * 5) and fewer.at(idx).shape == (2, fewer.dim)
    assert torch.equal(fewer.at(idx)[:, :10], full.at(idx)[:, :10])  # x: the first 5 of 10 frequencies (sin, cos)
    assert parse_frequencies("") is None and parse_frequencies(" 4, 5 ") == (4, 5)
    selector = Selector(volume, SelectConfig(frequencies="4,5", progress=False))
    assert selector.features.dim == 4 + fewer.dim
    for bad in ("4", "4,5,6", "0,5", "a,b", "4,17"):
        with pytest.raises(ValueError, match=r"frequencies must be 'ALONG,ACROSS': two whole numbers from 1 to 16"):
            Selector(volume, SelectConfig(frequencies=bad, progress=False))


def test_lift_lands_on_the_target_surface(scene, scribbles):
    lifted = lift(scene.gt_volume, scribbles, scene.cameras[scene.reference], backend="torch")
    ids = torch.from_numpy(scene.gt_voxel_ids.astype(np.int64))
    fg_ids = ids[tuple(lifted.foreground.T)]
    assert (fg_ids == scene.target).float().mean() > 0.95
    bg_ids = ids[tuple(lifted.background.T)]
    assert (bg_ids != scene.target).float().mean() > 0.95
    # Lifting from another view through the homographies also lands on the target.
    test = scene.test
    other = generate_scribbles(scene.object_mask(test), seed=1, view=test)
    lifted_other = lift(scene.gt_volume, other, scene.cameras[test], backend="torch")
    assert (ids[tuple(lifted_other.foreground.T)] == scene.target).float().mean() > 0.8


@pytest.mark.parametrize("rule", LIFT_RULES)
def test_scribbles_in_empty_space_are_a_clear_error(scene, rule):
    mpi = scene.gt_volume
    empty = type(mpi)(torch.zeros_like(mpi.alpha), mpi.color, mpi.depths, mpi.camera, mpi.offset)
    s = generate_scribbles(scene.object_mask(scene.reference), seed=0)
    # the message names what the rule tests: the ray's opacity, or the paper's transmittance threshold
    said = "no voxel along their rays reaches transmittance" if rule == "first-surface" else "rays with opacity"
    with pytest.raises(ValueError, match=f"foreground scribble pixels hit empty space \\({said}"):
        lift(empty, s, scene.cameras[scene.reference], rule=rule, backend="torch")


def test_wrong_size_scribbles_are_a_clear_error(scene):
    s = Scribbles(np.ones((5, 5), bool), np.zeros((5, 5), bool))
    with pytest.raises(ValueError, match="scribble images are 5x5"):
        select(scene.gt_volume, s, config=FAST)


def test_classifier_learns_a_separable_problem():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(400, 5, generator=g)
    y = (x[:, 0] + 0.5 * x[:, 1] > 0).float()
    net, report = train_classifier(x, y, max_steps=150)
    acc = ((net(x) > 0).float() == y).float().mean()
    assert acc > 0.95 and report.held_out_accuracy > 0.85 and 10 <= report.steps <= 150
    with pytest.raises(ValueError, match="foreground and background"):
        train_classifier(x, torch.ones(400))


def separable(n: int, device: str = "cpu"):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(n, 5, generator=g)
    return x.to(device), (x[:, 0] - 0.3 * x[:, 2] > 0).float().to(device)


def test_cuda_graph_flag_is_the_same_training_off_the_gpu():
    x, y = separable(3000)  # more voxels than a batch: the batches are drawn
    a, ra = train_classifier(x, y, max_steps=60)
    b, rb = train_classifier(x, y, max_steps=60, cuda_graph=True)
    assert not ra.cuda_graph and not rb.cuda_graph and ra.steps == rb.steps
    assert torch.equal(a(x), b(x))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("n", [300, 3000])  # the whole set as one batch; drawn batches
def test_cuda_graph_training_takes_the_same_steps(n):
    x, y = separable(n, "cuda")
    a, ra = train_classifier(x, y, max_steps=120)
    b, rb = train_classifier(x, y, max_steps=120, cuda_graph=True)
    assert rb.cuda_graph and not ra.cuda_graph and ra.steps == rb.steps
    # The same steps from the same start; only the order of float sums may differ.
    assert torch.allclose(a(x), b(x), atol=1e-3, rtol=1e-3)


def test_selection_on_tiny_scene_renders_the_target(scene, scribbles, tmp_path):
    sel = select(scene.gt_volume, scribbles, scene.cameras[scene.reference], FAST)
    assert sel.info["features"] == ["ibr", "xyz"]
    for view in (scene.reference, scene.test):
        mask, cutout = sel.render(scene.cameras[view], backend="torch")
        assert mask.shape == scene.size and cutout.shape == (*scene.size, 3)
        assert mask_metrics(mask, scene.object_mask(view))["iou"] > 0.6
        assert (cutout.max(axis=2) <= mask + 1e-5).all(), "the cut-out is black outside the mask"
        assert np.allclose(sel.render_mask(scene.cameras[view], backend="torch"), mask, atol=1e-6)
    back = Selection.load(sel.save(tmp_path / "sel.npz"))
    assert torch.equal(back.labels, sel.labels) and back.info["features"] == ["ibr", "xyz"]
    assert np.allclose(back.render(scene.cameras[scene.test], backend="torch")[0],
                       sel.render(scene.cameras[scene.test], backend="torch")[0])


def test_stages_report_their_parts(scene, scribbles):
    """Each graph-cut stage's seconds split into the energy's terms, the cut and the connectivity, and the
    multi-view refinement's into its renders, GrabCuts and splats, within the stage."""
    photos = scene.photos(without=scene.test)
    sel = Selector(scene.gt_volume, SelectConfig(backend="torch", progress=False, max_steps=50, refine_views=2),
                   photos=photos).select(scribbles, scene.cameras[scene.reference])
    timings, parts = sel.info["timings"], sel.info["stage_parts"]
    assert set(parts) == {"postprocess", "multiview", "postprocess_multiview"}
    for stage, split in parts.items():
        names = {"render", "grabcut", "splat"} if stage == "multiview" else {"energy", "cut", "connected"}
        assert set(split) == names and min(split.values()) >= 0
        assert sum(split.values()) <= timings[stage]


def test_occluders_hide_the_mask(scene):
    # Select exactly the target's voxels: the rendered mask equals the visible-object mask,
    # occluded parts excluded (the transmittance is the whole scene's).
    ids = torch.from_numpy(scene.gt_voxel_ids == scene.target)
    sel = Selection(scene.gt_volume, ids.float(), ids)
    mask, _ = sel.render(scene.cameras[scene.test], backend="torch")
    assert mask_metrics(mask, scene.object_mask(scene.test))["iou"] > 0.9


def test_select_works_from_a_non_reference_view(scene):
    test = scene.test
    s = generate_scribbles(scene.object_mask(test), seed=2, view=test)
    cam = scene.cameras[test]
    sel = select(scene.gt_volume, s, cam, FAST)
    mask, _ = sel.render(scene.cameras[scene.reference], backend="torch")
    assert mask_metrics(mask, scene.object_mask(scene.reference))["iou"] > 0.5
    assert isinstance(cam, Camera)


def test_kept_features_give_the_same_selection(scene, scribbles, monkeypatch):
    """A Selector keeps the occupied voxels' features between selections when they fit its budget; built
    chunk by chunk instead (budget 0), the probabilities are the same."""
    import importlib

    S = importlib.import_module("nvos.select")  # the module (nvos.select, the attribute, is the function)

    config = SelectConfig(backend="torch", progress=False, max_steps=50, refine_views=0)
    kept = S.Selector(scene.gt_volume, config)
    features, rows = kept.occupied_features()
    assert torch.equal(features(rows), kept.features.flat(kept.occupied)) and kept._features is not None
    first = kept.select(scribbles).probability
    monkeypatch.setattr(S, "FEATURE_CACHE_BYTES", 0)
    built = S.Selector(scene.gt_volume, config)
    assert built.occupied_features()[0] == built.features.flat and built._features is None
    torch.manual_seed(0)
    assert torch.allclose(built.select(scribbles).probability, first, atol=1e-6)


@pytest.mark.parametrize("changes, message", [
    (dict(refine_prior=-1.0), "refine_prior must be >= 0"),
    (dict(refine_views=-2), "refine_views must be >= 0"),
    (dict(connected_alpha=float("nan")), "connected_alpha must be in"),
    (dict(connected_alpha=-0.5), "connected_alpha must be in"),
    (dict(background_share=-0.5), "background_share must be in"),
    (dict(background_share=1.5), "background_share must be in"),
    (dict(max_steps=0), "max_steps must be > 0"),
    (dict(lr=0.0), "lr must be > 0"),
    (dict(gamma=1.0), "gamma must be in"),
    (dict(refine_agreement=1.5), "refine_agreement must be in"),
    (dict(refine_removal=2.0), "refine_removal must be in"),
    (dict(position_reach=-0.5), "position_reach must be >= 0 or -1"),
])
def test_select_config_refuses_values_out_of_range(changes, message):
    with pytest.raises(ValueError, match=f"SelectConfig.{message}"):
        SelectConfig(**changes)
    SelectConfig(refine_agreement=-1.0, refine_prior=0.0, refine_views=0)  # the sentinels and "off" are fine


def test_position_reach_blends_the_two_classifiers(scene, scribbles):
    """``position_reach``: at a stroke voxel the MLP on every feature answers, far from every stroke the MLP without
    ``v_XYZ`` (the same as a selection on ``ibr`` alone); a reach beyond the volume is one MLP on every feature, the
    paper's, and the weight is exp(−½) at one reach × the foreground strokes' spread."""
    import importlib

    S = importlib.import_module("nvos.select")
    volume = scene.gt_volume
    config = dict(backend="torch", progress=False, max_steps=50, refine_views=0, postprocess=False,
                  connected=False, fenced=0.0)  # the voxels lifted below are then the selection's

    def probability(**changes):
        return Selector(volume, SelectConfig(**config, **changes)).select(scribbles).probability

    joint = probability(position_reach=0.0)
    assert torch.allclose(probability(position_reach=1e6), joint, atol=1e-5)
    selector = Selector(volume, SelectConfig(**config))
    assert selector.appearance_dim == 4 and Selector(volume, SelectConfig(**config, features="ibr")).appearance_dim == 0
    lifted = S.lift(volume, scribbles, scene.cameras[scene.reference], background_share=0.2)
    fg = lifted.foreground
    strokes = torch.zeros(volume.shape, dtype=torch.bool)
    strokes[tuple(torch.cat([fg, lifted.background]).T)] = True
    blended = probability(position_reach=1e-9)  # the stroke voxels' own probability stays the joint MLP's
    assert torch.allclose(blended[strokes], joint[strokes], atol=1e-5)
    assert torch.allclose(blended[~strokes], probability(features="ibr")[~strokes], atol=1e-5)
    assert torch.allclose(selector.position_weight(lifted, flat_indices(fg, volume.shape)), torch.ones(len(fg)))
    weight = selector.position_weight(lifted, torch.arange(volume.alpha.numel()))
    distance = torch.minimum(selector.terms.seed_distance("foreground", fg),
                             selector.terms.seed_distance("background", lifted.background)).reshape(-1)
    scale = float(S.spread(volume, fg))
    assert scale > 1 and torch.allclose(weight, torch.exp(-0.5 * (distance / scale) ** 2))
    order = distance.argsort()
    assert (weight[order].diff() <= 1e-7).all(), "the weight falls with the distance to the strokes"


def test_position_reach_and_solid_connectivity_by_volume(scene):
    """-1 (the default): the features without position answer far from the strokes in an MPI, not in a grid; the
    connectivity joins through α ≥ 0.3 in an MPI, 0.1 in a grid."""
    import importlib

    S = importlib.import_module("nvos.select")
    grid = make_scene("orbit", "tiny", seed=0).gt_volume
    assert S.position_reach(SelectConfig(), scene.gt_volume) == S.REACH_MPI > 0
    assert S.position_reach(SelectConfig(), grid) == S.REACH_GRID == 0
    assert S.position_reach(SelectConfig(position_reach=2.0), grid) == 2.0
    # the connectivity's solid voxels: an MPI's fit is solid well above its fog, a grid's less so
    assert S.connected_alpha(SelectConfig(), scene.gt_volume) == S.SOLID_MPI == 0.3
    assert S.connected_alpha(SelectConfig(), grid) == S.SOLID_GRID == 0.1
    assert S.connected_alpha(SelectConfig(connected_alpha=0), grid) == 0
    assert torch.equal(Selector(scene.gt_volume, SelectConfig(progress=False)).solid, scene.gt_volume.alpha >= 0.3)
    assert Selector(grid, SelectConfig(progress=False)).appearance_dim == 0
    strokes = generate_scribbles(scene.object_mask(scene.reference), seed=0, view=scene.reference)
    sel = select(scene.gt_volume, strokes, scene.cameras[scene.reference], FAST)
    assert sel.info["position_reach"] == S.REACH_MPI and sel.info["config"]["position_reach"] == -1


def test_spread_is_the_rms_distance_from_the_centre(scene):
    import importlib

    S = importlib.import_module("nvos.select")
    volume = scene.gt_volume
    voxels = torch.tensor([[2, 10, 10], [2, 10, 16]])  # two voxels 6 columns apart: 3 from their centre
    assert float(S.spread(volume, voxels)) == pytest.approx(3.0)
    assert float(S.spread(volume, voxels[:1])) == 0.0
