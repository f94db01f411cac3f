"""Strokes on several views, corrections reusing the last selection, and the simulated user."""

import json

import numpy as np
import pytest
import torch

from nvos.cli import main
from nvos.corrections import add_stroke, corrective_stroke, run_rounds, strokes_to_iou
from nvos.io_utils import write_png
from nvos.scribbles import Scribbles, erode, generate_scribbles
from nvos.select import SelectConfig, Selection, Selector, lift, lift_views, select
from nvos.select_cli import parse_view_strokes
from nvos.synthetic import make_scene

FAST = SelectConfig(progress=False, max_steps=100, update_steps=30, refine_views=3)


@pytest.fixture(scope="module")
def scene():
    s = make_scene("easy", "small", seed=0)
    s.masks = np.stack([s.object_mask(v) for v in range(len(s))])
    return s


def voxel_pixels(mpi, voxels, camera):
    """Pixels (u, v) of ``camera`` where the centres of MPI voxels (N, 3) (d, y, x) project."""
    points = mpi.world_points(voxels.cpu().numpy())
    uv, _ = camera.project(points)
    return np.round(uv).astype(int)


def test_strokes_on_a_second_view_land_on_the_reference_strokes_voxels(scene):
    mpi, ref, other = scene.gt_volume, scene.reference, 0
    inside = erode(scene.object_mask(ref), 2)  # the target's surface, away from its silhouette
    corner = np.zeros(scene.size, bool)
    corner[:3, :3] = True
    from_ref = lift(mpi, Scribbles(inside, corner), scene.cameras[ref], backend="torch").foreground
    # The same surface points drawn on another view: the voxels' centres seen from there.
    uv = voxel_pixels(mpi, from_ref, scene.cameras[other])
    h, w = scene.size
    seen = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    assert seen.mean() > 0.9
    stroke = np.zeros(scene.size, bool)
    stroke[uv[seen, 1], uv[seen, 0]] = True
    stroke &= erode(scene.object_mask(other), 1)  # strokes inside the target as that view sees it
    back = lift_views(mpi, [(scene.cameras[other], Scribbles(stroke, np.zeros_like(stroke))),
                            (scene.cameras[ref], Scribbles(np.zeros_like(corner), corner))],
                      backend="torch").foreground
    # Every voxel the second view's strokes reach is one of the reference strokes' voxels or next to one.
    gap = (back[:, None, :] - from_ref[None, :, :]).abs().amax(-1).amin(1)
    assert len(back) > 20 and (gap <= 1).float().mean() > 0.95
    ids = torch.from_numpy(scene.gt_voxel_ids.astype(np.int64))
    assert (ids[tuple(back.T)] == scene.target).float().mean() > 0.95


def test_lift_views_unites_views_and_names_bad_input(scene):
    mpi, ref, other = scene.gt_volume, scene.reference, 0
    a = generate_scribbles(scene.object_mask(ref), 0, view=ref)
    b = generate_scribbles(scene.object_mask(other), 1, view=other)
    one, two = (lift(mpi, s, scene.cameras[v], backend="torch") for s, v in ((a, ref), (b, other)))
    both = lift_views(mpi, [(scene.cameras[ref], a), (scene.cameras[other], b)], backend="torch")
    keys = {tuple(v) for v in both.foreground.tolist()}
    assert keys <= {tuple(v) for v in one.foreground.tolist() + two.foreground.tolist()}
    assert len(keys) >= max(len(one.foreground), len(two.foreground))
    only_fg = Scribbles(b.positive, np.zeros_like(b.negative), other)
    with pytest.raises(ValueError, match="background scribbles are empty"):
        lift_views(mpi, [(scene.cameras[other], only_fg)], backend="torch")  # one view needs both kinds
    with pytest.raises(ValueError, match="background scribbles are empty on every view"):
        lift_views(mpi, [(scene.cameras[other], only_fg), (scene.cameras[ref], only_fg)], backend="torch")
    nothing = Scribbles(np.zeros(scene.size, bool), np.zeros(scene.size, bool))
    with pytest.raises(ValueError, match="scribbles of this view are empty"):
        lift_views(mpi, [(scene.cameras[ref], a), (scene.cameras[other], nothing)], backend="torch")
    with pytest.raises(ValueError, match="no strokes"):
        lift_views(mpi, [], backend="torch")
    with pytest.raises(ValueError, match=r"strokes\[1\] must be a \(Camera, Scribbles\) pair"):
        select(mpi, [(scene.cameras[ref], a), a], config=FAST)


def test_a_correction_reuses_the_selection_and_the_file_keeps_every_view(scene, tmp_path):
    ref, other = scene.reference, next(v for v in range(len(scene)) if v not in (scene.reference, scene.test))
    a = generate_scribbles(scene.object_mask(ref), 0, view=ref, style="sparse")
    selector = Selector(scene.gt_volume, FAST, photos=scene.photos(without=scene.test))
    first = selector.select([(scene.cameras[ref], a)])
    assert first.info["update"] == {"warm_start": False}
    fg = erode(scene.object_mask(other), 2)
    strokes = [(scene.cameras[ref], a), (scene.cameras[other], Scribbles(fg, np.zeros_like(fg), other))]
    second = selector.select(strokes)
    assert second.info["update"] == {"warm_start": True} and second.info["train"]["steps"] == FAST.update_steps
    assert len(selector._surfaces) == 2  # each stroked view's lift surface, once
    assert any(c.same_as(scene.cameras[other]) for c, _ in selector._operators)  # the stroked view is refined
    assert selector.select([strokes[1], (scene.cameras[ref], a)]).info["update"]["warm_start"]  # order is free
    fewer = Scribbles(a.positive, np.zeros_like(a.negative), ref)  # a stroke removed: train afresh
    assert not selector.select([(scene.cameras[ref], fewer), strokes[1], (scene.cameras[1], a)]) \
        .info["update"]["warm_start"]
    back = Selection.load(second.save(tmp_path / "sel.npz"))
    assert len(back.strokes) == 2
    for (c0, s0), (c1, s1) in zip(second.strokes, back.strokes, strict=True):
        assert c0.same_as(c1) and s0.view == s1.view
        assert np.array_equal(s0.positive, s1.positive) and np.array_equal(s0.negative, s1.negative)
    assert back.info["strokes"][1] == {"view": other, "foreground_pixels": int(fg.sum()), "background_pixels": 0}


def test_corrective_stroke_goes_where_the_error_is_largest():
    gt = np.zeros((40, 60), bool)
    gt[10:30, 10:40] = True
    right = {0: gt.copy(), 1: gt.copy()}
    missed = gt.copy()
    missed[12:28, 25:40] = False  # view 1 misses a block of the object
    missed[:, 5] = True  # and selects a one-pixel line of background: no brush fits in it
    c = corrective_stroke({0: gt, 1: missed}, right, brush=2)
    assert c.view == 1 and c.kind == "foreground" and c.stroke.any()
    assert not (c.stroke & ~(gt & ~missed)).any()  # inside the missed region only
    leak = gt.copy()
    leak[30:38, 10:50] = True  # a false region below the object
    c = corrective_stroke({0: leak, 1: gt}, right, brush=2)
    assert c.view == 0 and c.kind == "background" and not (c.stroke & ~(leak & ~gt)).any()
    assert corrective_stroke({0: gt, 1: gt}, right) is None  # nothing wrong
    sliver = gt.copy()
    sliver[:, 5] = True
    assert corrective_stroke({0: sliver}, {0: gt}, brush=2) is None  # nothing a stroke fits in
    assert strokes_to_iou([{"strokes": 0, "iou": 0.8}, {"strokes": 1, "iou": 0.92}], 0.9, 10) == 1
    assert strokes_to_iou([{"strokes": 0, "iou": 0.8}], 0.9, 10) == 10


def test_simulated_user_corrects_a_sparse_selection(scene):
    ref, test = scene.reference, scene.test
    a = generate_scribbles(scene.object_mask(ref), 0, view=ref, style="sparse")
    selector = Selector(scene.gt_volume, FAST, photos=scene.photos(without=test))
    records = run_rounds(selector.select, [(scene.cameras[ref], a)], scene, test, 3)
    assert [r["strokes"] for r in records] == list(range(len(records))) and records[0]["kind"] == "initial"
    assert all(r["view"] != scene.names[test] for r in records)  # never the test view
    assert all(r["seconds"] is not None and r["seconds"] > 0 for r in records)
    last = selector._last[0]
    for camera, s in last:  # every stroke agrees with the ground truth of the view it was drawn on
        v = next(i for i, c in enumerate(scene.cameras) if c.same_as(camera))
        assert not (s.positive & ~scene.masks[v]).any() and not (s.negative & scene.masks[v]).any()
    assert records[-1]["iou"] >= records[0]["iou"] - 0.01
    with pytest.raises(ValueError, match="rounds must be >= 0"):
        run_rounds(selector.select, [(scene.cameras[ref], a)], scene, test, -1)


def test_add_stroke_joins_the_view_or_adds_one(scene):
    ref, other = scene.reference, 2
    a = generate_scribbles(scene.object_mask(ref), 0, view=ref)
    stroke = np.zeros(scene.size, bool)
    stroke[5:8, 5:20] = True
    from nvos.corrections import Correction

    bg = Correction(ref, "background", stroke | a.positive, 0, 0)
    (camera, joined), = add_stroke([(scene.cameras[ref], a)], scene.cameras[ref], bg)
    assert camera is scene.cameras[ref] and joined.negative[stroke].all() and not joined.positive.any()
    fg = Correction(other, "foreground", stroke, 0, 0)
    out = add_stroke([(scene.cameras[ref], a)], scene.cameras[other], fg)
    assert len(out) == 2 and out[1][1].view == other and np.array_equal(out[1][1].positive, stroke)
    assert not out[1][1].negative.any()


def test_parse_view_strokes_and_its_errors(tmp_path):
    assert parse_view_strokes("view003:a.png:b.png") == ("view003", ["a.png"], ["b.png"])
    assert parse_view_strokes("4::b.png") == ("4", [], ["b.png"])
    write_png(tmp_path / "pos_0.png", np.zeros((4, 4), np.uint8))
    assert parse_view_strokes(f"7:{tmp_path}") == ("7", [str(tmp_path / "pos_0.png")], [])
    for bad, message in (("view003", "expected VIEW:POS.png:NEG.png"), ("v:a:b:c", "two images"),
                         ("v::", "at least one image"), (f"v:{tmp_path / 'nope'}", "is not a folder"),
                         (":a.png:b.png", "expected VIEW")):
        with pytest.raises(ValueError, match=message):
            parse_view_strokes(bad)


def test_select_cli_takes_strokes_on_several_views(tmp_path, scene, capsys):
    tiny = make_scene("easy", "tiny")
    ref, other = tiny.reference, 0
    a = generate_scribbles(tiny.object_mask(ref), 0, view=ref)
    write_png(tmp_path / "pos.png", a.positive.astype(np.uint8) * 255)
    write_png(tmp_path / "neg.png", a.negative.astype(np.uint8) * 255)
    folder = tmp_path / "views" / tiny.names[other]
    write_png(folder / "pos_0.png", erode(tiny.object_mask(other), 1).astype(np.uint8) * 255)
    args = ["--out", str(tmp_path / "s"), "--no-progress", "--max-steps", "30", "--refine-views", "0"]
    assert main(["select", "synthetic:easy:tiny", "--pos", str(tmp_path / "pos.png"), "--neg",
                 str(tmp_path / "neg.png"), "--strokes", f"{tiny.names[other]}:{folder}", *args]) == 0
    sel = Selection.load(tmp_path / "s" / "selection.npz")
    assert [s.view for _, s in sel.strokes] == [ref, other] and not sel.strokes[1][1].negative.any()
    summary = json.loads((tmp_path / "s" / "selection.json").read_text())
    assert summary["stroked_views"] == [tiny.names[ref], tiny.names[other]]
    assert (tmp_path / "s" / f"scribbles_overlay_{tiny.names[other]}.png").is_file()
    assert main(["select", "synthetic:easy:tiny", "--scribbles", str(tmp_path / "views"),
                 "--strokes", f"{tiny.names[ref]}:{tmp_path / 'pos.png'}:{tmp_path / 'neg.png'}", *args]) == 0
    capsys.readouterr()
    for bad, message in ((["--strokes", "nowhere:a.png:b.png"], "no view named 'nowhere'"),
                         (["--strokes", "view001"], "expected VIEW:POS.png:NEG.png"),
                         ([], "no strokes given"),
                         (["--strokes", f"{tiny.names[other]}:{folder}"], "no background scribble image")):
        assert main(["select", "synthetic:easy:tiny", *bad, *args]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and message in err, err
