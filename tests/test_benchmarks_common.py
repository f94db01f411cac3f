"""benchmarks/_common.py: the ``--backend`` list keeps what is installed and says what it skipped."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

# By file, not by putting benchmarks/ on sys.path: its maxflow.py would shadow PyMaxflow's module.
_spec = importlib.util.spec_from_file_location("_common", Path(__file__).parents[1] / "benchmarks" / "_common.py")
_common = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_common)

WITHOUT_WARP = {"taichi": "ok", "warp": "not installed (pip install nvos[warp])", "torch": "ok"}


@pytest.fixture
def no_warp(monkeypatch):
    monkeypatch.setattr(_common.nvos_kernels, "available_backends", lambda: dict(WITHOUT_WARP))


def test_missing_backend_is_skipped_with_a_message(no_warp, capsys):
    assert _common.installed_backends("taichi,warp") == (["taichi"], {"warp": WITHOUT_WARP["warp"]})
    assert "# skipped backend warp: not installed (pip install nvos[warp])" in capsys.readouterr().out
    assert _common.installed_backends(" Torch ,taichi") == (["torch", "taichi"], {})
    assert capsys.readouterr().out == ""


def test_nothing_left_or_unknown_is_a_clear_error(no_warp):
    with pytest.raises(SystemExit, match=r"--backend 'warp': none of these backends can run here"):
        _common.installed_backends("warp")
    with pytest.raises(SystemExit, match=r"--backend 'taichi,cuda': expected a comma list of taichi, warp, torch "
                                         r"\(unknown: cuda\)"):
        _common.installed_backends("taichi,cuda")


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_real_eval_runs_dtu_in_an_mpi_and_in_a_grid(tmp_path):
    """``real_eval.py`` / ``corrections.py`` scenes: DTU in both kinds of volume, each with its kind's fit; ``--volume``
    keeps one kind; the synthetic presets are MPIs."""
    import argparse

    from nvos.fit import FitConfig
    from nvos.fit_grid import GridFitConfig

    real_eval = _load("real_eval")
    for folder in ("spinnerf/statue", "dtu/scan24"):
        (tmp_path / folder).mkdir(parents=True)
    p = argparse.ArgumentParser()
    real_eval.scene_options(p, "out")

    def runs(*argv):
        return {name: (scale, fit, kind) for name, _, scale, fit, _, kind in
                real_eval.runs(p.parse_args(["--data", str(tmp_path), *argv]))}

    every = runs()
    assert set(every) == {"statue", "dtu_scan24", "dtu_scan24_grid"}
    scale, fit, kind = every["dtu_scan24_grid"]
    assert kind == "grid" and isinstance(fit, GridFitConfig) and scale == 0.125 and fit.time_limit == 300
    assert every["dtu_scan24"][2] == "mpi" and isinstance(every["dtu_scan24"][1], FitConfig)
    assert set(runs("--volume", "grid", "--synthetic")) == {"dtu_scan24_grid"}
    paper = runs("--paper", "--volume", "grid", "--paper-time-limit", "180")["dtu_scan24_grid"]
    assert paper[0] == 0.5 and paper[1].preset == "paper" and paper[1].time_limit == 180
    mpis = runs("--volume", "mpi", "--synthetic")
    assert "dtu_scan24_grid" not in mpis and set(mpis) >= {"statue", "dtu_scan24", "easy_exact", "easy_fitted"}
    assert {kind for _, _, kind in mpis.values()} == {"mpi"}
    assert set(runs("--synthetic", "--no-real")) == {f"{s}_{k}" for s in ("easy", "occlusion", "camouflage")
                                                     for k in ("exact", "fitted")}
    assert set(runs("--synthetic", "--no-real", "--scenes", "easy_fitted,camouflage_exact")) == {
        "easy_fitted", "camouflage_exact"}  # named presets only, with or without the real captures
    twice = runs("--upscale", "2", "--volume", "mpi")
    assert twice["statue"][0] == 0.5 and twice["dtu_scan24"][0] == 0.25
    assert twice["statue"][1].steps == 600 and twice["statue"][1].time_limit == 300
    with pytest.raises(SystemExit, match="--upscale must be > 0"):
        runs("--upscale", "0")
    half = runs("--paper", "--stored-scale", "0.5")  # a copy stored at half size: read at scale 1 for the paper's 0.5
    assert half["dtu_scan24"][0] == 1.0 and half["statue"][0] == 2.0
    with pytest.raises(SystemExit, match=r"--stored-scale must be in \(0, 1\]"):
        runs("--stored-scale", "2")


def test_resized_capture_reads_back_as_the_capture_read_at_that_scale(tmp_path):
    """``resized_capture.py``: the copy, read at scale 1, has the cameras, masks, views and bounds of the capture read
    at the copy's scale; its images differ by the JPEG's rounding only; it never overwrites a folder."""
    import sys

    import numpy as np

    from nvos.io import open_scene

    resized = _load("resized_capture")
    resized.write_idr(open_scene("synthetic:easy:tiny"), tmp_path / "capture")  # a capture on disk, 64x48
    source = open_scene(tmp_path / "capture", 0.5)
    resized.write_idr(source, tmp_path / "copy")
    copy = open_scene(tmp_path / "copy")
    assert copy.names == source.names and (copy.reference, copy.test) == (source.reference, source.test)
    assert copy.images.shape == source.images.shape and np.abs(copy.images - source.images).mean() < 0.02
    assert np.array_equal(copy.masks, source.masks)
    assert copy.near == pytest.approx(source.near) and copy.far == pytest.approx(source.far)
    for a, b in zip(source.cameras, copy.cameras, strict=True):
        np.testing.assert_allclose(b.K, a.K, atol=1e-9)
        np.testing.assert_allclose(b.R, a.R, atol=1e-9)
        np.testing.assert_allclose(b.t, a.t, atol=1e-9)
    argv = sys.argv
    try:
        sys.argv = ["resized_capture.py", str(tmp_path / "capture"), "--scale", "0.5", "--out", str(tmp_path / "copy")]
        with pytest.raises(SystemExit, match="exists"):
            resized.main()
    finally:
        sys.argv = argv


def test_stage_seconds_puts_each_stages_parts_beside_it():
    info = {"timings": {"lift": 0.1, "postprocess": 2.0},
            "stage_parts": {"postprocess": {"energy": 1.5, "cut": 0.4, "connected": 0.1}}}
    assert _common.stage_seconds(info) == {"lift": 0.1, "postprocess": 2.0, "postprocess.energy": 1.5,
                                           "postprocess.cut": 0.4, "postprocess.connected": 0.1}
    assert _common.with_parts(("lift", "postprocess", "multiview", "render")) == (
        "lift", "postprocess", "postprocess.energy", "postprocess.cut", "postprocess.connected",
        "multiview", "multiview.render", "multiview.grabcut", "multiview.splat", "render")


def test_parse_variant_reads_settings_of_several_dataclasses():
    from nvos.postprocess import PostprocessConfig
    from nvos.select import SelectConfig

    settings = {"": SelectConfig, "pp": PostprocessConfig}
    name, changes = _common.parse_variant("weak=pp.w2:1,refine_views:0,connected:false", {}, settings, "a setting")
    assert name == "weak" and changes == {"": {"refine_views": 0, "connected": False}, "pp": {"w2": 1.0}}
    assert _common.parse_variant("pe=frequencies:8,10,pp.w2:1", {}, settings, "a setting")[1] == {
        "": {"frequencies": "8,10"}, "pp": {"w2": 1.0}}
    assert _common.parse_variant("paper", {"paper": {"": {"lift": "first-surface"}}}, settings, "a setting") == (
        "paper", {"": {"lift": "first-surface"}})
    with pytest.raises(SystemExit, match=r"variant 'bad': 'pp.nope' is not a setting"):
        _common.parse_variant("bad=pp.nope:1", {}, settings, "a setting")
    with pytest.raises(SystemExit, match=r"unknown variant 'other' \(known: paper; or name=key:value,...\)"):
        _common.parse_variant("other", {"paper": {}}, settings, "a setting")


def test_stage_diagnosis_ends_at_the_evaluations_selection(tmp_path):
    """The last stage is ours as ``nvos eval`` scores it (same scene, strokes, test view); each stage is drawn."""
    import cv2

    from nvos.evaluate import EvalConfig, run_eval
    from nvos.select import SelectConfig

    stages = _load("stage_diagnosis")
    variants = [("default", {"": {}, "pp": {}}), ("no_seeds", {"": {}, "pp": {"w2": 0.0}})]
    rows, views = stages.diagnose("synthetic:easy:tiny", 1.0, None, False, "mpi", ["sparse"], variants,
                                  cache=str(tmp_path / "cache"), pictures=tmp_path / "pictures", views=True)
    assert [(r["style"], r["variant"]) for r in rows] == [("sparse", "default"), ("sparse", "no_seeds")]
    config = EvalConfig(out=str(tmp_path / "eval"), scribble_style="sparse", methods="ours")
    ours = run_eval("synthetic:easy:tiny", config, SelectConfig(progress=False))["ours"]["iou"]
    assert rows[0]["refined"] == pytest.approx(ours, abs=1e-6)
    assert all(0 <= r[stage] <= 1 for r in rows for stage in stages.STAGES)
    picture = cv2.imread(str(tmp_path / "pictures" / "sparse" / "default.png"))
    assert picture.shape[1] == 4 * 48 and picture.shape[0] == 36  # the tiny preset's 48x36 test view, 4 stages
    # every refinement view of a synthetic scene has a mask; the reference view is refined first
    from nvos.io import open_scene

    scene = open_scene("synthetic:easy:tiny")
    assert len(views) == SelectConfig().refine_views and views[0]["view"] == scene.names[scene.reference]
    assert all(0 <= v[k] <= 1 for v in views for k in ("rendered", "refined", "agreement", "colour_overlap"))


def test_real_eval_runs_only_the_methods_named(tmp_path, monkeypatch, capsys):
    """``--methods``: the rows named, ours' ablations and the baselines alike; an unknown one is a clear error."""
    real_eval = _load("real_eval")
    argv = ["real_eval.py", "--synthetic", "--no-real", "--scenes", "easy_exact", "--styles", "generated",
            "--out", str(tmp_path)]
    monkeypatch.setattr("sys.argv", [*argv, "--methods", "grabcut,nope"])
    with pytest.raises(SystemExit):
        real_eval.main()
    assert "--methods 'grabcut,nope': unknown ['nope']" in capsys.readouterr().err
    monkeypatch.setattr("sys.argv", [*argv, "--methods", "grabcut,graph_cut_2d"])
    assert real_eval.main() == 0
    rows = json.loads((tmp_path / "real_eval.json").read_text())["rows"]
    assert sorted(r["method"] for r in rows) == ["grabcut", "graph_cut_2d"]
    assert all(r["iou"] > 0.5 for r in rows)  # the exact preset, the generator's strokes


def test_fit_grid_reads_a_synthetic_scene_at_its_size_and_profiles_steps(tmp_path, monkeypatch, capsys):
    """``fit_grid.py --scene synthetic:…`` needs no ``--scale`` (captures on disk default to 0.25, which a
    synthetic scene refuses); ``--profile N`` times N steps at the final level instead of fitting."""
    fit_grid = _load("fit_grid")
    common = ["fit_grid.py", "--scene", "synthetic:orbit:tiny", "--holdout", "3", "--resolution", "8",
              "--upsample-at", "", "--time-limit", "0", "--no-progress"]
    monkeypatch.setattr("sys.argv", [*common, "--steps", "5", "--json", str(tmp_path / "fit.json")])
    assert fit_grid.main() == 0
    row = json.loads((tmp_path / "fit.json").read_text())["result"]
    assert row["size"] == "48x36" and row["steps"] == 5
    monkeypatch.setattr("sys.argv", [*common, "--profile", "3"])
    assert fit_grid.main() == 0
    assert "3 steps, grid [8, 5, 8]:" in capsys.readouterr().out


def test_fitted_diagnosis_carries_orbit_labels_onto_a_grid_by_position(tmp_path, monkeypatch, capsys):
    """The exact grid given as the "fitted" one gets its own labels back: the oracle scores 1 in both views."""
    from nvos.synthetic import make_scene

    diagnosis = _load("fitted_diagnosis")
    path = make_scene("orbit").gt_volume.save(tmp_path / "exact.npz")
    monkeypatch.setattr("sys.argv", ["fitted_diagnosis.py", "--preset", "orbit", "--grid", str(path),
                                     "--json", str(tmp_path / "oracle.json")])
    assert diagnosis.main() == 0
    oracle = json.loads((tmp_path / "oracle.json").read_text())["oracle_iou"]
    assert oracle == {"exact/view000": 1.0, "exact/view003": 1.0, "fitted/view000": 1.0, "fitted/view003": 1.0}
