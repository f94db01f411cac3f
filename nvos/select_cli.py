"""`nvos select`: select an object in the user's own capture from scribbles drawn on one view.

``nvos select SCENE --pos POS.png --neg NEG.png [--ref I] [--mpi FILE] [--out DIR]``:

1. Load the capture (:func:`nvos.io.open_scene`; ``--scale`` resizes it).
2. The MPI in view I: ``--mpi FILE``, else the fitted MPI cached for this scene and these fit
   settings, else fit one (:func:`nvos.evaluate.obtain_mpi`: cached in ``--cache-dir``, else
   ``$NVOS_CACHE_DIR``, else ``--out``), so a second selection on the same scene does not fit
   again. The fit's budget is chosen by the device and printed first (:func:`nvos.fit.budget_line`:
   300 s on the CPU, the step count on CUDA; ``--steps`` / ``--time-limit`` change it).
3. Read the scribbles (any non-black pixel is a stroke; several ``--pos`` / ``--neg`` images
   are united), drawn on view I at any size of it (the full-size photo too): resized to the
   loaded scale when the aspect ratio matches (:func:`nvos.scribbles.fit_to_size`, no stroke
   lost), with at least one foreground and one background stroke.
4. Select (:func:`nvos.select.select`) and write to ``--out``: ``selection.npz`` (with the
   capture's cameras and view names), ``scribbles_overlay.png``, and for every view
   ``views/<name>_mask.png`` and ``views/<name>_cutout.png``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from .config import add_options, from_args, option
from .evaluate import add_fit_options, default_cache_dir, fit_config_from_args, obtain_mpi
from .io import open_scene
from .io_utils import write_json, write_png
from .scribbles import draw_scribbles, read_scribbles
from .select import SelectConfig, select


@dataclass
class _SelectCommand:
    """Options of `nvos select` besides the selection settings."""

    ref: str | None = option(None, "the view the scribbles are drawn on (index or name; default: the scene's "
                                   "reference, the view nearest the mean camera)")
    mpi: str | None = option(None, "MPI file (.npz) to select in (default: fit one, or reuse the cached fit)")
    out: str = option("nvos-select", "output folder")
    scale: float = option(1.0, "resize the capture's images by this factor when loading")
    device: str = option("cpu", "torch device: cpu or cuda")
    cache_dir: str | None = option(None, "where fitted MPIs are cached (default: $NVOS_CACHE_DIR, else --out)")


def run_select(spec: str, positive: list[str], negative: list[str], *, ref: str | None = None,
               mpi_path: str | None = None, out: str = "nvos-select", scale: float = 1.0, device: str = "cpu",
               cache_dir: str | None = None, select_config: SelectConfig | None = None,
               fit_config=None) -> dict[str, Any]:
    """Steps 1-4 of the module docstring; returns a summary (also written to ``out/selection.json``)."""
    select_config = select_config or SelectConfig()
    t0 = time.perf_counter()
    scene = open_scene(spec, scale)
    reference = scene.reference if ref is None else scene.view(ref)
    # Read the scribbles before any fitting, so a bad file fails at once.
    scribbles = read_scribbles(positive, negative, view=reference, size=scene.size)
    mpi, mpi_info = obtain_mpi(scene, spec, reference, mpi_path=mpi_path, fit_config=fit_config, scale=scale,
                               cache_dir=cache_dir or default_cache_dir(out), device=device)
    selection = select(mpi, scribbles, scene.cameras[reference], select_config,
                       photos=scene.photos())
    selection.cameras, selection.camera_names = list(scene.cameras), list(scene.names)
    out_dir = Path(out)
    selection.save(out_dir / "selection.npz")
    write_png(out_dir / "scribbles_overlay.png", draw_scribbles(scene.images[reference], scribbles))
    for i in tqdm(range(len(scene)), desc="render views", unit="view", disable=not select_config.progress):
        mask, cutout = selection.render(scene.cameras[i], backend=select_config.backend)
        write_png(out_dir / "views" / f"{scene.names[i]}_mask.png", mask)
        write_png(out_dir / "views" / f"{scene.names[i]}_cutout.png", cutout)
    summary = {
        "scene": str(spec), "reference_view": {"index": reference, "name": scene.names[reference]},
        "scribbles": {"positive": [str(p) for p in positive], "negative": [str(p) for p in negative]},
        "mpi": {**mpi_info, "shape": list(mpi.shape)}, "views": len(scene),
        "selected_voxels": selection.info["selected_voxels"], "timings": selection.info["timings"],
        "seconds": time.perf_counter() - t0,
    }
    write_json(out_dir / "selection.json", summary)
    return summary


def register(subparsers) -> None:
    """Add ``nvos select`` to the CLI."""
    p = subparsers.add_parser(
        "select", help="select an object in your capture from scribbles on one view",
        description="Lift foreground / background scribbles drawn on view --ref into the scene's MPI (fitted once "
                    "and cached, or --mpi), select the object in 3D, and write the selection file, the mask and "
                    "cut-out of every view, and an overlay of the scribbles to --out.")
    p.add_argument("scene", metavar="SCENE", help="capture folder (poses_bounds.npy, cameras_sphere.npz or "
                                                  "transforms.json) or synthetic:PRESET[:SIZE]")
    p.add_argument("--pos", action="append", required=True, metavar="POS.png",
                   help="foreground scribble image drawn on view --ref, at any scale of it (non-black = stroke; "
                        "repeatable)")
    p.add_argument("--neg", action="append", required=True, metavar="NEG.png",
                   help="background scribble image drawn on view --ref, at any scale of it (repeatable)")
    add_options(p, _SelectCommand)
    add_options(p, SelectConfig)
    add_fit_options(p)

    def run(args) -> int:
        command = from_args(_SelectCommand, args)
        summary = run_select(args.scene, args.pos, args.neg, ref=command.ref, mpi_path=command.mpi,
                             out=command.out, scale=command.scale, device=command.device,
                             cache_dir=command.cache_dir, select_config=from_args(SelectConfig, args),
                             fit_config=fit_config_from_args(args))
        print(f"selected {summary['selected_voxels']} voxels from view {summary['reference_view']['name']} "
              f"(MPI {summary['mpi']['source']}) in {summary['seconds']:.1f} s")
        print(f"wrote {command.out}/selection.npz and {summary['views']} views' masks and cut-outs in "
              f"{command.out}/views/")
        return 0

    p.set_defaults(run=run)

