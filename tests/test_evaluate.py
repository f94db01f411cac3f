"""`nvos eval` and `nvos select` headless on tiny captures: outputs, the MPI cache, clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_io import one_thread, write_llff, write_png  # noqa: F401 - one_thread is a fixture

from nvos.cli import main
from nvos.evaluate import METHODS
from nvos.select import Selection
from nvos.synthetic import make_scene

TINY = ["--no-progress", "--max-steps", "100"]


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def synth():
    return make_scene("easy", "tiny")


@pytest.fixture()
def fake_fit(monkeypatch, synth):
    """``nvos.fit.fit`` replaced by the exact MPI, counting calls (the fit itself is tested in test_fit)."""
    fit = pytest.importorskip("nvos.fit", reason="nvos.fit (MPI fitting) is not in this checkout")
    calls = []

    def fake(scene, reference=None, config=None):
        calls.append((reference, config))
        return fit.FitResult(synth.gt_volume, {"view000": 99.0}, 98.0)

    monkeypatch.setattr(fit, "fit", fake)
    return calls


def test_eval_synthetic_writes_every_method(tmp_path):
    out = tmp_path / "ev"
    assert main(["eval", "synthetic:easy:tiny", "--out", str(out), "--all-views", *TINY]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(METHODS) <= set(metrics)
    for name in METHODS:
        m = metrics[name]
        assert 0 <= m["iou"] <= 1 and 0 <= m["acc"] <= 1 and np.isfinite(m["psnr"]) and -1 <= m["ssim"] <= 1
        assert len(m["views"]) == 19 and set(m["all_views_mean"]) == {"iou", "acc", "psnr", "ssim"}
        for pic in ("image", "gt_mask", "pred_mask", "overlay", "cutout", "summary"):
            assert (out / name / f"test_{pic}.png").stat().st_size > 100
    assert metrics["ours"]["iou"] > 0.85 and metrics["ours"]["iou"] > metrics["projected_scribbles"]["iou"]
    run = metrics["_run"]
    assert run["volume"]["source"] == "ground truth (synthetic)"
    assert run["reference_view"]["name"] == "view007" and run["test_view"]["name"] == "view000"
    assert (out / "reference_scribbles.png").is_file() and (out / "scribbles" / "pos_0.png").is_file()


def test_eval_capture_fits_once_then_reuses_the_cache(tmp_path, synth, fake_fit, capsys):
    root = write_llff(tmp_path / "cap", synth)
    args = ["eval", str(root), "--methods", "ours,grabcut", "--ref", "view007", "--test", "view000",
            "--steps", "10", *TINY]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    first = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert first["_run"]["volume"]["source"] == "fitted" and len(fake_fit) == 1
    assert fake_fit[0][1].holdout == "0" and fake_fit[0][1].steps == 10  # the scored view is held out of the fit
    assert fake_fit[0][1].time_limit == 300 and first["_run"]["volume"]["fit"]["time_limit"] == 300
    assert "fit budget: 10 steps or 300 s on cpu (change with --steps / --time-limit" in capsys.readouterr().out
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    second = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert second["_run"]["volume"]["source"] == "cache" and len(fake_fit) == 1
    assert "fit budget" not in capsys.readouterr().out  # nothing is fitted
    # The key holds the resolved budget: the device's 300 s given explicitly is the same fit.
    assert main([*args, "--out", str(tmp_path / "a"), "--time-limit", "300"]) == 0 and len(fake_fit) == 1
    assert second["_run"]["volume"]["heldout_psnr"] == {"view000": 99.0}  # the fit's report is cached beside it
    assert second["ours"]["iou"] == pytest.approx(first["ours"]["iou"]) and first["ours"]["iou"] > 0.85
    assert set(second) == {"ours", "grabcut", "_run"}
    # Other fit settings are another MPI: fitted again.
    assert main([*args, "--out", str(tmp_path / "a"), "--steps", "20"]) == 0 and len(fake_fit) == 2


def test_eval_with_mpi_file_and_scribble_folder(tmp_path, synth):
    root = write_llff(tmp_path / "cap", synth)
    synth.gt_volume.save(tmp_path / "mpi.npz")
    main(["eval", "synthetic:easy:tiny", "--out", str(tmp_path / "gen"), "--methods", "projected_scribbles", *TINY])
    args = ["eval", str(root), "--mpi", str(tmp_path / "mpi.npz"), "--scribbles", str(tmp_path / "gen" / "scribbles"),
            "--methods", "ours", "--out", str(tmp_path / "b"), "--ref", "7", *TINY]
    assert main(args) == 0
    metrics = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert metrics["_run"]["volume"]["source"] == "file" and metrics["_run"]["scribbles"].startswith("files in")
    assert metrics["ours"]["iou"] > 0.85


def test_eval_scribble_style_is_drawn_and_recorded(tmp_path, synth, capsys):
    from nvos.scribbles import generate_scribbles, read_scribble_folder

    out = tmp_path / "st"
    args = ["eval", "synthetic:easy:tiny", "--methods", "projected_scribbles", "--out", str(out), *TINY]
    assert main([*args, "--scribble-style", "outline", "--scribble-seed", "2"]) == 0
    run = json.loads((out / "metrics.json").read_text())["_run"]
    assert run["scribbles"] == "generated, style outline, seed 2"
    assert run["config"]["eval"]["scribble_style"] == "outline"
    want = generate_scribbles(synth.masks[synth.reference], 2, style="outline")
    got = read_scribble_folder(out / "scribbles")
    assert np.array_equal(got.positive, want.positive) and np.array_equal(got.negative, want.negative)
    assert main([*args, "--scribble-style", "dots"]) == 2
    assert "unknown scribble style 'dots'; choose from generated, outline, sparse" in capsys.readouterr().err


def test_eval_and_select_read_scribbles_drawn_at_full_size(tmp_path, synth, capsys):
    from nvos.scribbles import generate_scribbles, read_scribble_folder

    s = generate_scribbles(synth.masks[synth.reference], 0)
    big = tmp_path / "full"  # the strokes drawn on the photo at twice the view's size
    for name, m in (("pos_0.png", s.positive), ("neg_0.png", s.negative)):
        write_png(big / name, np.kron(m, np.ones((2, 2), bool)).astype(np.uint8) * 255)
    out = tmp_path / "ev"
    assert main(["eval", "synthetic:easy:tiny", "--scribbles", str(big), "--methods", "projected_scribbles",
                 "--out", str(out), *TINY]) == 0
    used = read_scribble_folder(out / "scribbles")
    assert np.array_equal(used.positive, s.positive) and np.array_equal(used.negative, s.negative)
    write_png(tmp_path / "wide.png", np.ones((36, 60), np.uint8) * 255)
    assert main(["select", "synthetic:easy:tiny", "--pos", str(tmp_path / "wide.png"), "--neg",
                 str(big / "neg_0.png"), "--out", str(tmp_path / "s"), *TINY]) == 2
    assert "wide.png is 36x60 (HxW) but the view is 36x48, and not the same aspect ratio" in capsys.readouterr().err


def test_cache_keys_of_explicit_budgets_are_unchanged():
    from nvos.evaluate import cache_path
    from nvos.fit import FitConfig, resolve_budget

    # Pinned: the keys these settings had before time_limit defaulted to "by device" and before the coarser
    # copies (pyramid), reference-ray priors and schedule existed (off: the fit as it was), so existing caches stay
    # valid (explicit --time-limit; on CUDA the automatic budget is the old default 0).
    spec, ref = "synthetic:easy:tiny", "view007"
    earlier = dict(distortion=0.0, sample_color=0.0, c2f="image", init_max_alpha=0.999, pyramid=0)
    assert cache_path(spec, 1.0, ref, FitConfig(time_limit=240, **earlier), "c").name == \
        "mpi-synthetic_easy_tiny-19217ec163d6.npz"
    # a setting that acts only through the copies (fine_lr) does not move the key while they are off
    assert cache_path(spec, 1.0, ref, FitConfig(time_limit=240, **earlier, fine_lr=0.5), "c").name == \
        "mpi-synthetic_easy_tiny-19217ec163d6.npz"
    auto_cuda = resolve_budget(FitConfig(device="cuda", **earlier))
    assert cache_path(spec, 1.0, ref, auto_cuda, "c").name == "mpi-synthetic_easy_tiny-80fabdfd03fc.npz"
    # Today's defaults are another fit: another key.
    assert cache_path(spec, 1.0, ref, FitConfig(time_limit=240), "c").name != "mpi-synthetic_easy_tiny-19217ec163d6.npz"
    # lr_decay at -1 is the volume's own factor (an MPI's 1, a grid's 0.1, which grid keys held before -1 existed)
    assert cache_path(spec, 1.0, ref, FitConfig(time_limit=240, **earlier, lr_decay=1.0), "c").name == \
        "mpi-synthetic_easy_tiny-19217ec163d6.npz"
    from nvos.fit_grid import GridFitConfig
    grid = [cache_path(spec, 1.0, ref, GridFitConfig(lr_decay=d), "c", kind="grid").name for d in (-1, 0.1, 0.5)]
    assert grid[0] == grid[1] != grid[2]
    # so is pyramid at -1: a volume's default copies are the fit's key, and a new default a new key
    from nvos.fit import PYRAMID_GRID, PYRAMID_MPI
    for config, levels in ((FitConfig, PYRAMID_MPI), (GridFitConfig, PYRAMID_GRID)):
        kind = "grid" if config is GridFitConfig else "mpi"
        keys = {p: cache_path(spec, 1.0, ref, config(pyramid=p), "c", kind=kind).name for p in (-1, levels, 2)}
        assert keys[-1] == keys[levels] != keys[2], keys


def test_eval_clear_errors(tmp_path, synth, capsys):
    root = write_llff(tmp_path / "nomask", synth, masks=False)
    assert main(["eval", str(root), "--out", str(tmp_path / "x"), "--mpi", "none.npz", *TINY]) == 2
    assert "has no ground-truth mask" in capsys.readouterr().err
    assert main(["eval", "synthetic:easy:tiny", "--methods", "ours,magic", "--out", str(tmp_path / "x"), *TINY]) == 2
    assert "unknown methods ['magic']" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x"), *TINY]) == 2
    assert "does not exist" in capsys.readouterr().err


def scribble_files(tmp_path, synth, size=None):
    ref = synth.reference
    from nvos.scribbles import generate_scribbles

    s = generate_scribbles(synth.object_mask(ref), 0, view=ref)
    pos, neg = s.positive.astype(np.uint8) * 255, s.negative.astype(np.uint8) * 255
    if size:
        pos, neg = np.zeros(size, np.uint8), np.zeros(size, np.uint8)
    write_png(tmp_path / "pos.png", pos)
    write_png(tmp_path / "neg.png", neg)
    return ["--pos", str(tmp_path / "pos.png"), "--neg", str(tmp_path / "neg.png")]


def test_select_on_a_capture_writes_views_and_reuses_the_fit(tmp_path, synth, fake_fit):
    root = write_llff(tmp_path / "cap", synth, masks=False)
    strokes = scribble_files(tmp_path, synth)
    out = tmp_path / "sel"
    assert main(["select", str(root), *strokes, "--ref", "view007", "--out", str(out), *TINY]) == 0
    assert len(fake_fit) == 1
    sel = Selection.load(out / "selection.npz")
    assert sel.camera_names == synth.names and len(sel.cameras) == 20 and sel.labels.any()
    for name in synth.names:
        assert (out / "views" / f"{name}_mask.png").is_file() and (out / "views" / f"{name}_cutout.png").is_file()
    assert (out / "scribbles_overlay.png").is_file()
    import cv2

    mask = cv2.imread(str(out / "views" / "view000_mask.png"), cv2.IMREAD_GRAYSCALE)
    from nvos.metrics import mask_metrics

    assert mask_metrics(mask, synth.object_mask(0))["iou"] > 0.85
    # A second selection on the same scene (same out / cache) does not fit again.
    assert main(["select", str(root), *strokes, "--ref", "view007", "--out", str(out), *TINY]) == 0
    assert len(fake_fit) == 1
    assert json.loads((out / "selection.json").read_text())["volume"]["source"] == "cache"


def test_select_bad_scribbles_are_one_line_errors(tmp_path, synth, capsys):
    strokes = scribble_files(tmp_path, synth, size=(10, 12))
    assert main(["select", "synthetic:easy:tiny", *strokes, "--out", str(tmp_path / "s"), *TINY]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "is 10x12 (HxW) but the view is 36x48" in err
    empty = scribble_files(tmp_path, synth, size=(36, 48))
    assert main(["select", "synthetic:easy:tiny", *empty, "--out", str(tmp_path / "s"), *TINY]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "foreground scribbles are empty" in err


def test_eval_flags_set_the_grid_fit():
    """`nvos eval --volume grid` passes the grid fit's own flags and the shared budget to the grid fit; a flag of
    the MPI fit there is a clear error."""
    from nvos.cli import build_parser
    from nvos.evaluate import fit_config_from_args
    from nvos.fit_grid import GridFitConfig

    parse = build_parser().parse_args
    config = fit_config_from_args(parse(["eval", "synthetic:orbit:tiny", "--volume", "grid", "--resolution", "16",
                                         "--tv-density", "0.001", "--time-limit", "5", "--steps", "7"]))
    assert isinstance(config, GridFitConfig)
    assert (config.resolution, config.tv_density, config.time_limit, config.steps) == (16, 0.001, 5.0, 7)
    with pytest.raises(ValueError, match="--planes apply only to --volume mpi"):
        fit_config_from_args(parse(["eval", "synthetic:orbit:tiny", "--volume", "grid", "--planes", "8"]))
    with pytest.raises(ValueError, match="--resolution apply only to --volume grid"):
        fit_config_from_args(parse(["select", "synthetic:easy:tiny", "--resolution", "16"]))


def test_energy_flags_set_ours_graph_cut(tmp_path, capsys):
    """`--energy-*` flags (every command that selects) set ours' PostprocessConfig, apart from same-named settings
    of the fit (`--planes`) and the baselines (`--smoothness`); eval records the energy; a bad value is a clear
    error."""
    from nvos.cli import build_parser
    from nvos.postprocess import PostprocessConfig, energy_from_args

    parse = build_parser().parse_args
    for command in (["eval", "synthetic:easy:tiny"], ["select", "synthetic:easy:tiny"], ["serve", "easy"], ["demo"]):
        args = parse([*command, "--energy-depth-prior", "0", "--energy-planes", "3", "--energy-smoothness", "0.5"])
        assert energy_from_args(args) == PostprocessConfig(depth_prior=0.0, planes=3, smoothness=0.5)
    args = parse(["eval", "synthetic:easy:tiny", "--planes", "8", "--smoothness", "7", "--energy-w2", "4"])
    assert energy_from_args(args) == PostprocessConfig(w2=4.0) and (args.planes, args.smoothness) == (8, 7.0)
    out = tmp_path / "ev"
    assert main(["eval", "synthetic:easy:tiny", "--out", str(out), "--methods", "ours", "--energy-depth-prior", "0",
                 "--energy-contrast-falloff", "0", *TINY]) == 0
    energy = json.loads((out / "metrics.json").read_text())["_run"]["config"]["energy"]
    assert energy["depth_prior"] == 0 and energy["contrast_falloff"] == 0 and energy["w1"] == 1
    used = Selection.load(out / "ours" / "selection.npz").info["postprocess"]  # what ours' cut ran with
    assert used["depth_prior"] == 0 and used["contrast_falloff"] == 0
    assert main(["eval", "synthetic:easy:tiny", "--out", str(out), "--methods", "ours", "--energy-smoothness", "-1",
                 *TINY]) == 2
    assert "PostprocessConfig.smoothness must be >= 0, got -1.0" in capsys.readouterr().err
