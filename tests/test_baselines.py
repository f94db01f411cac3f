"""Baselines on a tiny synthetic capture: sensible IoU, hard constraints, the 2D-mask transfer."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_io import one_thread  # noqa: F401 - the fixture

from nvos.baselines import BASELINES, BaselineConfig, grabcut, lazy_snapping, lift_mask, run_baseline
from nvos.metrics import mask_metrics
from nvos.scribbles import generate_scribbles
from nvos.synthetic import make_scene

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def case():
    scene = make_scene("easy", "tiny")
    ref = scene.reference
    return scene, generate_scribbles(scene.object_mask(ref), 0, view=ref)


def test_lift_mask_reproduces_the_mask_in_its_view_and_carries_it(case):
    scene, _ = case
    ref, test = scene.reference, scene.test
    mpi = scene.gt_volume
    labels = lift_mask(mpi, scene.object_mask(ref), scene.cameras[ref])
    assert labels.shape == mpi.shape and labels.dtype == torch.bool
    from nvos.baselines import as_selection

    sel = as_selection(mpi, labels, {})
    assert mask_metrics(sel.render(scene.cameras[ref])[0], scene.object_mask(ref))["iou"] > 0.95
    # The target is a sphere seen from nearby: most of what the test view sees was seen from the reference.
    assert mask_metrics(sel.render(scene.cameras[test])[0], scene.object_mask(test))["iou"] > 0.8
    assert not lift_mask(mpi, np.zeros(scene.size, bool), scene.cameras[ref]).any()
    assert lift_mask(mpi, np.ones(scene.size, bool), scene.cameras[ref]).float().mean() > 0.3
    with pytest.raises(ValueError, match=r"mask is \(3, 3\) but the view is \(36, 48\)"):
        lift_mask(mpi, np.zeros((3, 3), bool), scene.cameras[ref])


def test_2d_methods_keep_hard_constraints(case):
    scene, scribbles = case
    image = scene.images[scene.reference]
    for mask in (lazy_snapping(image, scribbles), grabcut(image, scribbles)):
        assert mask.shape == scene.size and mask.dtype == bool
        assert mask[scribbles.positive].all() and not mask[scribbles.negative].any()


def test_lazy_snapping_smoothness_removes_speckle(case):
    scene, scribbles = case
    image = scene.images[scene.reference]
    rough = lazy_snapping(image, scribbles, BaselineConfig(smoothness=0.0))
    smooth = lazy_snapping(image, scribbles)
    boundary = lambda m: (m[1:] != m[:-1]).sum() + (m[:, 1:] != m[:, :-1]).sum()  # noqa: E731
    assert boundary(smooth) < boundary(rough)


# Bounds at tiny size, measured (2-core CPU): projected 0.55, 2D graph cut 0.60, GrabCut 0.92, 3D graph cut 0.78.
MIN_IOU = {"projected_scribbles": 0.3, "graph_cut_2d": 0.4, "grabcut": 0.8, "graph_cut_3d": 0.7}


@pytest.mark.parametrize("name", BASELINES)
def test_baselines_give_sensible_iou(case, name):
    scene, scribbles = case
    ref, test = scene.reference, scene.test
    sel = run_baseline(name, scene.gt_volume, scene.images[ref], scribbles, scene.cameras[ref])
    assert sel.labels.shape == scene.gt_volume.shape and sel.info["method"] == name
    iou = mask_metrics(sel.render(scene.cameras[test])[0], scene.object_mask(test))["iou"]
    assert MIN_IOU[name] < iou <= 1


def test_unknown_baseline_and_bad_scribbles(case):
    scene, scribbles = case
    ref = scene.reference
    with pytest.raises(ValueError, match="unknown baseline 'magic'"):
        run_baseline("magic", scene.gt_volume, scene.images[ref], scribbles, scene.cameras[ref])
    empty = type(scribbles)(np.zeros(scene.size, bool), scribbles.negative, ref)
    with pytest.raises(ValueError, match="foreground scribbles are empty"):
        run_baseline("grabcut", scene.gt_volume, scene.images[ref], empty, scene.cameras[ref])
