"""`nvos eval`: the NVOS evaluation protocol on a capture with ground-truth masks, ours and the baselines.

Protocol:
    1. The scene: a capture folder (:func:`nvos.io.load_scene`, layout detected) or
       ``synthetic:PRESET[:SIZE]``. Reference and test views: ``--ref`` / ``--test``, else the
       scene's documented defaults (:mod:`nvos.io.common`; synthetic scenes: the grid's centre
       and a corner view).
    2. Scribbles on the reference view: NVOS files (``--scribbles DIR`` with ``pos_*.png`` /
       ``neg_*.png``; drawn at another scale of the same image: resized to the view), else
       :func:`nvos.scribbles.generate_scribbles` from the reference's ground-truth mask with
       ``--scribble-seed`` in ``--scribble-style`` (generated, outline, sparse).
    3. The volume (``--volume mpi``: planes in the reference view; ``grid``: a dense world grid,
       for captures around an object): ``--mpi FILE`` (a volume file of either kind); else for
       synthetic scenes the exact ground-truth volume (unless ``--fit``); else fitted
       (:func:`nvos.fit.fit`, :func:`nvos.fit_grid.fit_grid`; the test view held out of the fit)
       and cached (:func:`obtain_volume`), so a rerun reuses it.
    4. Every method (``ours`` = :func:`nvos.select.select`; the baselines of
       :mod:`nvos.baselines`) makes a selection of that volume, rendered into the test view and
       scored there (IoU, Acc; PSNR, SSIM of the cut-out on the ground truth's tight box,
       :mod:`nvos.metrics`); with ``--all-views`` also on every other masked view, and their mean.
    5. ``metrics.json``: one entry per method by name (``iou``, ``acc``, ``psnr``, ``ssim``,
       ``seconds``, ``reference_view`` scores, ``views`` / ``all_views_mean`` with
       ``--all-views``), plus ``"_run"`` (scene, views, the volume's kind and source, settings). PNGs:
       ``reference_scribbles.png`` and, per method, ``<method>/test_{image,gt_mask,pred_mask,
       overlay,cutout,summary}.png`` (:func:`nvos.demo.write_view_pictures`).

Fit cache: ``<cache dir>/<kind>-<scene name>-<key>.npz`` (kind ``mpi`` or ``grid``), the key a hash of
the scene's absolute path, the load scale, the reference view and every fit setting that changes the result. The
cache dir is ``--cache-dir``, else ``$NVOS_CACHE_DIR``, else the output folder; the fit's report
(held-out PSNR, seconds, settings) sits beside it as ``.json``.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from .baselines import BASELINES, SINGLE_VIEW, BaselineConfig, run_baseline
from .config import add_options, from_args, option
from .corrections import run_rounds
from .demo import evaluate_view, write_view_pictures
from .features import parse_features
from .io import SYNTHETIC_PREFIX, open_scene, scene_masks
from .io_utils import write_json, write_png
from .mvs import MVSConfig, features_with_mvs
from .postprocess import PostprocessConfig, add_energy_options, energy_from_args
from .scene import Scene
from .scribbles import Scribbles, draw_scribbles, generate_scribbles, read_scribble_folder, write_scribbles
from .select import SelectConfig, Selection, Selector
from .volumes import Volume, load_volume, volume_kinds

METHODS = ("ours", *BASELINES)
#: Fit settings that do not change the fitted MPI (left out of the cache key).
_NOT_IN_KEY = ("progress", "eval_every")
#: Fit settings added after the key's format, left out of the key at these values (the fit they had before
#: they existed), so fits cached before then are still found.
_KEY_ONLY_UNLESS = {"distortion": 0.0, "sample_color": 0.0, "c2f": "image", "sh_degree": 0.0, "pyramid": 0.0,
                    "fine_lr": 1.0, "lr_decay": 1.0, "depth_spread": 0.0, "tighten_box": False,
                    "entropy_from": 0.0, "sh_from": 0.0, "exposure": False,
                    "lr_exposure": 0.01}
#: Fit settings that act only through another one, left out of the key while that one is 0 (off)
_KEY_ONLY_WITH = {"fine_lr": "pyramid", "lr_exposure": "exposure", "spread_margin": "depth_spread"}


@dataclass
class EvalConfig:
    """What `nvos eval` runs on and where it writes."""

    out: str = option("nvos-eval", "output folder (metrics.json, PNGs, the cached MPI)")
    ref: str | None = option(None, "reference view (index or name; default: the scene's documented default)")
    test: str | None = option(None, "test view (index or name; default: the scene's documented default)")
    scale: float = option(1.0, "resize the capture's images by this factor when loading (CPU: try 0.25-0.5)")
    device: str = option("cpu", "torch device: cpu or cuda")
    all_views: bool = option(False, "also score every other view with a ground-truth mask (and their mean)")
    volume: str = option("mpi", "the volume to select in when one is fitted: mpi (planes in the reference view: "
                                "forward-facing captures) or grid (a dense world grid: captures around an object)")
    mpi: str | None = option(None, "volume file (.npz: an MPI or a grid) to select in; default: ground truth "
                                   "(synthetic) or fit and cache one")
    fit: bool = option(False, "synthetic scenes: fit a volume to the photos instead of using the exact one")
    scribbles: str | None = option(None, "folder of NVOS scribbles (pos_*.png, neg_*.png) on the reference view; "
                                         "default: generated from the reference's ground-truth mask")
    scribble_seed: int = option(0, "seed of the generated scribbles")
    scribble_style: str = option("generated", "style of the generated scribbles: generated (several random "
                                              "strokes), outline (a stroke along the object's medial axis and a "
                                              "loop around it), sparse (one short stroke of each kind)")
    methods: str = option(",".join(METHODS), "comma-separated methods to run and score")
    rounds: int = option(0, "simulated corrections (nvos.corrections): after the selection, this many rounds of one "
                            "corrective stroke each, on the capture view (never the test view) with the most wrong "
                            "pixels; metrics.json records 'rounds' per method; 0: none")
    cache_dir: str | None = option(None, "where fitted MPIs are cached (default: $NVOS_CACHE_DIR, else --out)")


def parse_methods(text: str) -> list[str]:
    names = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in names if m not in METHODS]
    if unknown or not names:
        raise ValueError(f"unknown methods {unknown or text!r}; choose from {', '.join(METHODS)}")
    return names


# ---------------------------------------------------------------- the volume


def fit_settings(fit_config) -> dict[str, Any]:
    """The fit settings that change the volume; numbers as floats, so ``150`` and ``150.0`` are one key."""
    def norm(v):
        return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else v

    settings = asdict(fit_config)
    # -1 chooses by volume: the key holds what it chose, so a new default is a new fit
    settings["lr_decay"] = fit_config.learning_rate_decay()
    settings["pyramid"] = fit_config.pyramid_levels()
    return {k: norm(v) for k, v in settings.items()
            if k not in _NOT_IN_KEY and not (k in _KEY_ONLY_UNLESS and norm(v) == _KEY_ONLY_UNLESS[k])
            and not (k in _KEY_ONLY_WITH and settings.get(_KEY_ONLY_WITH[k]) == 0)}


def cache_path(spec: str, scale: float, reference_name: str, fit_config, cache_dir: str | os.PathLike,
               kind: str = "mpi") -> Path:
    """Where the volume of ``kind`` fitted to scene ``spec`` with these settings is cached (module docstring)."""
    text = str(spec)
    scene_id = text if text.startswith(SYNTHETIC_PREFIX) else str(Path(text).expanduser().resolve())
    key = json.dumps({"scene": scene_id, "scale": scale, "reference": reference_name,
                      "fit": fit_settings(fit_config)}, sort_keys=True, default=str)
    digest = hashlib.sha1(key.encode()).hexdigest()[:12]
    name = "".join(c if c.isalnum() or c in "-_" else "_" for c in Path(scene_id.rstrip("/")).name)
    return Path(cache_dir) / f"{kind}-{name}-{digest}.npz"


def default_cache_dir(out: str | os.PathLike) -> Path:
    return Path(os.environ.get("NVOS_CACHE_DIR") or out)


def fitter(kind: str):
    """``(config class, fit function, budget functions)`` of a volume kind's fit (:mod:`nvos.fit`,
    :mod:`nvos.fit_grid`)."""
    if kind not in volume_kinds():
        raise ValueError(f"unknown volume kind {kind!r}; choose from {', '.join(volume_kinds())}")
    try:
        if kind == "grid":
            from .fit_grid import GridFitConfig as config_class
            from .fit_grid import fit_grid as fit_fn
        else:
            from .fit import FitConfig as config_class
            from .fit import fit as fit_fn
        from .fit import budget_line, resolve_budget
    except ImportError as e:
        raise ValueError(f"fitting a volume needs nvos.fit / nvos.fit_grid, which are not available ({e}); "
                         "pass --mpi FILE") from None
    return config_class, fit_fn, resolve_budget, budget_line


def obtain_volume(scene: Scene, spec: str, reference: int, *, path: str | None = None, fit: bool = False,
                  kind: str = "mpi", fit_config=None, scale: float = 1.0, cache_dir: str | os.PathLike = ".",
                  device: str = "cpu") -> tuple[Volume, dict[str, Any]]:
    """The volume to select in, and where it came from (``{"kind": ..., "source": ..., "path": ...}``).

    ``path`` (a volume file of any kind) wins; a synthetic scene gives its ground-truth volume unless ``fit``;
    otherwise the cached fit of ``kind`` for these settings (``fit_config``, default the kind's defaults),
    fitting and caching it when there is none.
    """
    if path:
        volume = load_volume(path, device)
        return volume, {"kind": volume.kind, "source": "file", "path": str(path)}
    gt = getattr(scene, "gt_volume", None)
    if gt is not None and not fit:
        return gt.to(device), {"kind": gt.kind, "source": "ground truth (synthetic)"}
    config_class, fit_fn, resolve_budget, budget_line = fitter(kind)
    # The device's budget (time_limit -1) resolved before the key: an automatic and an explicit budget
    # of the same seconds are one fit.
    fit_config = resolve_budget(replace(fit_config or config_class(), device=device))
    if fit_config.holdout == "test":  # hold out the view we score, whatever --test chose
        fit_config = replace(fit_config, holdout="none" if scene.test == reference else str(scene.test))
    cached = cache_path(spec, scale, scene.names[reference], fit_config, cache_dir, kind)
    report_path = cached.with_suffix(".json")  # how the cached fit went, beside it
    if cached.is_file():
        report = json.loads(report_path.read_text()) if report_path.is_file() else {}
        return load_volume(cached, device), {**report, "kind": kind, "source": "cache", "path": str(cached)}
    print(budget_line(fit_config), flush=True)
    t0 = time.perf_counter()
    result = fit_fn(scene, reference, fit_config)
    report = {"fit_seconds": time.perf_counter() - t0, "heldout_psnr": result.heldout_psnr,
              "heldout_ssim": result.heldout_ssim, "heldout_fog": result.heldout_fog,
              "train_psnr": result.train_psnr, "fit": fit_settings(fit_config), "fit_info": result.info}
    result.volume.save(cached)
    write_json(report_path, report)
    return result.volume.to(device), {**report, "kind": kind, "source": "fitted", "path": str(cached)}


# ---------------------------------------------------------------- evaluation


def reference_scribbles(scene: Scene, reference: int, folder: str | None, seed: int,
                        style: str = "generated") -> tuple[Scribbles, str]:
    """Scribbles on the reference view: read from ``folder`` (resized to the view when drawn at another
    scale) or generated from its mask in ``style`` (:data:`nvos.scribbles.SCRIBBLE_STYLES`)."""
    if folder:
        return read_scribble_folder(folder, view=reference, size=scene.size), f"files in {folder}"
    scribbles = generate_scribbles(ground_truth(scene, reference), seed, view=reference, style=style)
    return scribbles, f"generated, style {style}, seed {seed}"


def ground_truth(scene: Scene, view: int) -> np.ndarray:
    if view not in scene_masks(scene):
        raise ValueError(f"view {view} ({scene.names[view]}) has no ground-truth mask; nvos eval scores views "
                         f"with masks (this scene has {len(scene_masks(scene))})")
    return scene.masks[view]


def score(selection: Selection, scene: Scene, views: list[int], backend: str | None) -> dict[str, dict[str, float]]:
    """Metrics of ``selection`` on each view, by view name."""
    return {scene.names[v]: evaluate_view(selection, scene.images[v], ground_truth(scene, v), scene.cameras[v],
                                          backend=backend)[0] for v in views}


def run_eval(spec: str, config: EvalConfig, select_config: SelectConfig | None = None,
             baseline_config: BaselineConfig | None = None, fit_config=None,
             mvs_config: MVSConfig | None = None,
             postprocess_config: PostprocessConfig | None = None) -> dict[str, Any]:
    """Run the protocol of the module docstring; returns what ``metrics.json`` holds (``postprocess_config``: ours'
    graph-cut energy, default :class:`~nvos.postprocess.PostprocessConfig`)."""
    select_config = select_config or SelectConfig()
    baseline_config = baseline_config or BaselineConfig()
    methods = parse_methods(config.methods)
    out = Path(config.out)
    t0 = time.perf_counter()
    scene = open_scene(spec, config.scale, device=config.device)
    ref = scene.reference if config.ref is None else scene.view(config.ref)
    test = scene.test if config.test is None else scene.view(config.test)
    if test == ref:
        raise ValueError(f"the test view must differ from the reference view ({scene.names[ref]})")
    scene.test = test
    gt_test = ground_truth(scene, test)
    scribbles, scribble_source = reference_scribbles(scene, ref, config.scribbles, config.scribble_seed,
                                                     config.scribble_style)
    t_scene = time.perf_counter() - t0
    volume, volume_info = obtain_volume(scene, spec, ref, path=config.mpi, fit=config.fit, kind=config.volume,
                                        fit_config=fit_config, scale=config.scale,
                                        cache_dir=config.cache_dir or default_cache_dir(out), device=config.device)
    others = [v for v in scene_masks(scene) if v not in (ref, test)] if config.all_views else []
    cam_ref, backend = scene.cameras[ref], select_config.backend
    has_ref_mask = ref in scene_masks(scene)
    mvs, mvs_info = None, {}
    if "ours" in methods:  # v_MVS when asked for and weights exist (else dropped, with a warning)
        features, mvs, mvs_info = features_with_mvs(select_config.features, mvs_config or MVSConfig(), volume,
                                                    scene.images, scene.cameras, ref, backend=backend)
        select_config = replace(select_config, features=features)
    photos = scene.photos(without=test)  # what the selection may refine against: never the scored view
    result: dict[str, Any] = {}
    for name in tqdm(methods, desc="methods", disable=not select_config.progress or len(methods) < 2):
        t = time.perf_counter()
        if name == "ours":
            selector = Selector(volume, select_config, mvs=mvs, photos=photos, postprocess_config=postprocess_config)
            select_views = selector.select
        else:
            def select_views(strokes, name=name):
                return run_baseline(name, volume, scene.images[ref], strokes, None, baseline_config,
                                    backend=backend)
        selection = select_views([(cam_ref, scribbles)])
        seconds = time.perf_counter() - t
        metrics, mask, cutout = evaluate_view(selection, scene.images[test], gt_test, scene.cameras[test],
                                              backend=backend)
        entry: dict[str, Any] = {**metrics, "seconds": seconds, "timings": selection.info.get("timings")}
        if has_ref_mask:
            entry["reference_view"] = score(selection, scene, [ref], backend)[scene.names[ref]]
        if others:
            views = {scene.names[test]: metrics, **score(selection, scene, others, backend)}
            entry["views"] = views
            entry["all_views_mean"] = {k: float(np.mean([m[k] for m in views.values()])) for k in metrics}
        if config.rounds > 0 and name in SINGLE_VIEW:
            entry["rounds"] = None
            entry["rounds_note"] = "a 2D method on the reference photo: it cannot take strokes on another view"
        elif config.rounds > 0:
            entry["rounds"] = [{k: r[k] for k in ("strokes", "view", "kind", "iou", "seconds", "timings")} for r in
                               run_rounds(select_views, [(cam_ref, scribbles)], scene, test, config.rounds,
                                          views=[v for v in scene_masks(scene) if v != test], first=selection,
                                          backend=backend)]
        result[name] = entry
        write_view_pictures(out / name, "test", scene.images[test], gt_test, mask, cutout)
        if name == "ours":
            selection.save(out / "ours" / "selection.npz")
    result["_run"] = {
        "scene": str(spec), "layout": getattr(scene, "layout", "synthetic"), "views": len(scene),
        "size": list(scene.size), "scale": config.scale, "device": config.device,
        "reference_view": {"index": ref, "name": scene.names[ref]},
        "test_view": {"index": test, "name": scene.names[test]},
        "all_views": [scene.names[v] for v in others], "scribbles": scribble_source,
        "features": list(parse_features(select_config.features)) if "ours" in methods else None, **mvs_info,
        "volume": {**volume_info, "shape": list(volume.shape)},
        "seconds": {"scene": t_scene, "total": time.perf_counter() - t0},
        "config": {"eval": asdict(config), "select": asdict(select_config), "baselines": asdict(baseline_config),
                   "energy": asdict(postprocess_config or PostprocessConfig())},
    }
    write_png(out / "reference_scribbles.png", draw_scribbles(scene.images[ref], scribbles))
    write_scribbles(out / "scribbles", scribbles)
    write_json(out / "metrics.json", result)
    return result


def format_table(result: dict[str, Any]) -> str:
    """The metrics of every method as a small text table."""
    rows = [f"{'method':<22}{'IoU':>7}{'Acc':>7}{'PSNR':>8}{'SSIM':>7}{'s':>8}"]
    for name, m in result.items():
        if not name.startswith("_"):
            rows.append(f"{name:<22}{m['iou']:7.3f}{m['acc']:7.3f}{m['psnr']:8.2f}{m['ssim']:7.3f}{m['seconds']:8.1f}")
    return "\n".join(rows)


def add_fit_options(parser) -> None:
    """The fits' settings as flags (:func:`nvos.fit.add_fit_flags`: the MPI fit's, the grid fit's own in a group),
    less those the command sets itself (device, seed, backend, progress, holdout)."""
    try:
        from .fit import add_fit_flags
    except ImportError:
        return
    add_fit_flags(parser, skip=("device", "seed", "backend", "progress", "holdout"))


def fit_config_from_args(args):
    """The fit settings of the flags for the volume kind of ``--volume`` (:func:`nvos.fit.fit_config_from_flags`:
    a flag of the other kind is a ValueError), on the command's device and progress setting."""
    try:
        from .fit import fit_config_from_flags
    except ImportError:
        return None
    return replace(fit_config_from_flags(args, getattr(args, "volume", "mpi")), device=args.device,
                   progress=args.progress)


def register(subparsers) -> None:
    """Add ``nvos eval`` to the CLI."""
    p = subparsers.add_parser(
        "eval", help="score ours and the baselines on a capture with ground-truth masks",
        description="The NVOS protocol: scribbles on a reference view (generated from its ground-truth mask, or "
                    "given), a selection by every method, scored in a held-out test view (IoU, Acc, cut-out PSNR "
                    "and SSIM). SCENE is a capture folder (poses_bounds.npy: LLFF / SPIn-NeRF; cameras_sphere.npz: "
                    "IDR / NeuS; transforms.json: NeRF) or synthetic:PRESET[:SIZE]. Writes metrics.json and PNGs "
                    "to --out; a fitted volume is cached and reused.")
    p.add_argument("scene", metavar="SCENE", help="capture folder or synthetic:PRESET[:SIZE] (presets easy, "
                                                  "occlusion, camouflage, orbit; sizes tiny, small, default)")
    add_options(p, EvalConfig)
    add_options(p, SelectConfig)
    add_options(p, MVSConfig)
    add_options(p, BaselineConfig, skip=("seed", "gamma", "lift"))
    add_energy_options(p)
    add_fit_options(p)

    def run(args) -> int:
        config = from_args(EvalConfig, args)
        select_config = from_args(SelectConfig, args)
        baseline_config = from_args(BaselineConfig, args)  # seed, gamma, lift: the selection's flags
        torch.manual_seed(select_config.seed)
        result = run_eval(args.scene, config, select_config, baseline_config, fit_config_from_args(args),
                          from_args(MVSConfig, args), energy_from_args(args))
        run_info = result["_run"]
        print(f"{args.scene}: reference {run_info['reference_view']['name']}, test {run_info['test_view']['name']}, "
              f"{run_info['volume']['kind']} {run_info['volume']['source']} {tuple(run_info['volume']['shape'])}")
        print(format_table(result))
        for name, entry in result.items():
            if entry.get("rounds"):
                print(f"{name} rounds, test IoU: " + " ".join(f"{r['iou']:.3f}" for r in entry["rounds"]))
            elif "rounds_note" in entry:
                print(f"{name} rounds: none ({entry['rounds_note']})")
        print(f"wrote {Path(config.out) / 'metrics.json'} and pictures")
        return 0

    p.set_defaults(run=run)
