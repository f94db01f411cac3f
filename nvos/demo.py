"""`nvos demo`: the whole job on a bundled synthetic capture, with numbers and pictures."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .config import option
from .io_utils import write_json, write_png
from .metrics import cutout_metrics, mask_metrics
from .mvs import MVSConfig, features_with_mvs
from .postprocess import PostprocessConfig, add_energy_options, energy_from_args
from .scribbles import draw_scribbles, generate_scribbles, write_scribbles
from .select import SelectConfig, Selection, select
from .synthetic import PRESETS, SIZES, make_scene
from .visualize import overlay, side_by_side


@dataclass
class DemoConfig:
    """What the demo runs on and where it writes."""

    out: str = option("nvos-demo", "output folder (metrics.json, PNGs, selection.npz)")
    preset: str = option("easy", f"synthetic scene: one of {', '.join(PRESETS)}")
    size: str = option("default", f"scene size: one of {', '.join(SIZES)}")
    scene_seed: int = option(0, "seed of the scene's textures")
    scribble_seed: int = option(0, "seed of the generated scribbles")
    scribble_style: str = option("generated", "style of the generated scribbles: generated, outline, sparse")
    device: str = option("cpu", "torch device: cpu or cuda")


def evaluate_view(selection: Selection, image: np.ndarray, gt_mask: np.ndarray, camera, *, backend=None):
    """Render the selection into a view and score it: (metrics, predicted mask, cut-out)."""
    mask, cutout = selection.render(camera, backend=backend)
    metrics = {**mask_metrics(mask, gt_mask), **cutout_metrics(cutout, image, gt_mask)}
    return metrics, mask, cutout


def write_view_pictures(out: Path, prefix: str, image, gt_mask, mask, cutout) -> None:
    """PNGs of one evaluated view: image, ground truth, prediction, overlay, cut-out, and all in a row."""
    write_png(out / f"{prefix}_image.png", image)
    write_png(out / f"{prefix}_gt_mask.png", gt_mask)
    write_png(out / f"{prefix}_pred_mask.png", mask >= 0.5)
    ov = overlay(image, mask, gt_mask)
    write_png(out / f"{prefix}_overlay.png", ov)
    write_png(out / f"{prefix}_cutout.png", cutout)
    write_png(out / f"{prefix}_summary.png", side_by_side(image, ov, cutout))


def run_demo(config: DemoConfig, select_config: SelectConfig | None = None,
             mvs_config: MVSConfig | None = None,
             postprocess_config: PostprocessConfig | None = None) -> dict[str, Any]:
    """Generate the scene, scribble on the reference view, select in its exact volume (an MPI, or
    ``orbit``'s grid), score the test view, write files.

    With ``mvs`` among the features, ``v_MVS`` is built from the capture (:mod:`nvos.mvs`); without
    MVSNeRF weights it is dropped with a warning, and ``metrics.json`` lists the features used.

    Returns:
        The metrics dictionary also written to ``out/metrics.json``.
    """
    select_config = select_config or SelectConfig()
    out = Path(config.out)
    t0 = time.perf_counter()
    scene = make_scene(config.preset, config.size, config.scene_seed, device=config.device)  # Taichi: one device
    t_scene = time.perf_counter() - t0
    ref, test = scene.reference, scene.test
    scribbles = generate_scribbles(scene.object_mask(ref), config.scribble_seed, view=ref,
                                   style=config.scribble_style)
    volume = scene.gt_volume  # the exact volume: an MPI, or orbit's grid
    features, mvs, mvs_info = features_with_mvs(select_config.features, mvs_config or MVSConfig(), volume,
                                                scene.images, scene.cameras, ref, backend=select_config.backend)
    select_config = replace(select_config, features=features)
    selection = select(volume, scribbles, scene.cameras[ref], select_config, mvs=mvs,
                       photos=scene.photos(without=test), postprocess_config=postprocess_config)
    metrics, mask, cutout = evaluate_view(selection, scene.images[test], scene.object_mask(test), scene.cameras[test],
                                          backend=select_config.backend)
    ref_metrics, ref_mask, ref_cutout = evaluate_view(selection, scene.images[ref], scene.object_mask(ref),
                                                      scene.cameras[ref], backend=select_config.backend)
    result = {
        **metrics,
        "reference_view": {"index": ref, "name": scene.names[ref], **ref_metrics},
        "test_view": {"index": test, "name": scene.names[test]},
        "preset": config.preset, "size": config.size, "device": config.device,
        "volume": {"kind": volume.kind, "shape": list(volume.shape)},
        "features": selection.info["features"], **mvs_info, "postprocess": select_config.postprocess,
        "timings": {"scene": t_scene, **selection.info["timings"], "total": time.perf_counter() - t0},
        "selection": {k: selection.info[k] for k in ("train", "scribble_voxels", "selected_voxels",
                                                      "scribble_pixels_in_empty_space")},
        "config": {"demo": asdict(config), "select": asdict(select_config)},
    }
    write_png(out / "reference_scribbles.png", draw_scribbles(scene.images[ref], scribbles))
    write_scribbles(out / "scribbles", scribbles)
    write_view_pictures(out, "test", scene.images[test], scene.object_mask(test), mask, cutout)
    write_view_pictures(out, "reference", scene.images[ref], scene.object_mask(ref), ref_mask, ref_cutout)
    selection.save(out / "selection.npz")
    write_json(out / "metrics.json", result)
    return result


def register(subparsers) -> None:
    """Add ``nvos demo`` to the CLI."""
    from .config import add_options, from_args

    p = subparsers.add_parser(
        "demo", help="select an object in a bundled synthetic scene and score it",
        description="Generate a synthetic capture with exact ground truth, scribble on its reference view, select "
                    "the target in 3D and score the rendered mask in a held-out view. Writes metrics.json and PNGs "
                    "to --out.")
    add_options(p, DemoConfig)
    add_options(p, SelectConfig)
    add_options(p, MVSConfig)
    add_energy_options(p)

    def run(args) -> int:
        result = run_demo(from_args(DemoConfig, args), from_args(SelectConfig, args), from_args(MVSConfig, args),
                          energy_from_args(args))
        print(f"preset {result['preset']}: test view {result['test_view']['name']}  IoU {result['iou']:.3f}  "
              f"Acc {result['acc']:.3f}  PSNR {result['psnr']:.2f} dB  SSIM {result['ssim']:.3f}  "
              f"({result['timings']['total']:.1f} s)")
        print(f"wrote {args.out}/metrics.json and pictures ({args.out}/test_summary.png: image | overlay | cut-out)")
        return 0

    p.set_defaults(run=run)
