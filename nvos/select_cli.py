"""`nvos select`: select an object in the user's own capture from scribbles drawn on its views.

``nvos select SCENE --pos POS.png --neg NEG.png [--ref I] [--mpi FILE] [--out DIR]`` (strokes on one view),
``nvos select SCENE --strokes VIEW:POS.png:NEG.png [--strokes VIEW:FOLDER ...]`` (strokes on several views;
either image may be left out, ``VIEW::NEG.png``, when the other views carry that kind), or
``--scribbles DIR`` with one subfolder of ``pos_*.png`` / ``neg_*.png`` per view, named by the view:

1. Load the capture (:func:`nvos.io.open_scene`; ``--scale`` resizes it).
2. The volume: ``--mpi FILE`` (an MPI or a grid), else the fitted volume of ``--volume``'s kind (an MPI in
   view I, or a grid) cached for this scene and these fit settings, else fit one
   (:func:`nvos.evaluate.obtain_volume`: cached in ``--cache-dir``, else
   ``$NVOS_CACHE_DIR``, else ``--out``), so a second selection on the same scene does not fit
   again. The fit's budget is chosen by the device and printed first (:func:`nvos.fit.budget_line`:
   300 s on the CPU, the step count on CUDA; ``--steps`` / ``--time-limit`` change it).
3. Read the scribbles (any non-black pixel is a stroke; several images of one kind on one view
   are united), drawn on their view at any size of it (the full-size photo too): resized to the
   loaded scale when the aspect ratio matches (:func:`nvos.scribbles.fit_to_size`, no stroke
   lost), with at least one foreground and one background stroke over all views.
4. Select (:func:`nvos.select.select`) and write to ``--out``: ``selection.npz`` (with the
   capture's cameras and view names, and every view's strokes), ``scribbles_overlay.png`` (one per
   stroked view: ``scribbles_overlay_<name>.png`` when there are several), and for every view
   ``views/<name>_mask.png`` and ``views/<name>_cutout.png``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from .config import add_options, from_args, option
from .evaluate import add_fit_options, default_cache_dir, fit_config_from_args, obtain_volume
from .io import open_scene
from .io_utils import write_json, write_png
from .postprocess import PostprocessConfig, add_energy_options, energy_from_args
from .scene import Scene
from .scribbles import Scribbles, draw_scribbles, read_scribbles, scribble_files, view_folders
from .select import SelectConfig, select


@dataclass
class _SelectCommand:
    """Options of `nvos select` besides the selection settings."""

    ref: str | None = option(None, "the view the scribbles are drawn on (index or name; default: the scene's "
                                   "reference, the view nearest the mean camera)")
    volume: str = option("mpi", "the volume to fit when none is given: mpi (planes in the reference view: "
                                "forward-facing captures) or grid (a dense world grid: captures around an object)")
    mpi: str | None = option(None, "volume file (.npz: an MPI or a grid) to select in (default: fit one of "
                                   "--volume's kind, or reuse the cached fit)")
    out: str = option("nvos-select", "output folder")
    scale: float = option(1.0, "resize the capture's images by this factor when loading")
    device: str = option("cpu", "torch device: cpu or cuda")
    cache_dir: str | None = option(None, "where fitted volumes are cached (default: $NVOS_CACHE_DIR, else --out)")


def parse_view_strokes(text: str) -> tuple[str, list[str], list[str]]:
    """``VIEW:POS.png:NEG.png`` (either image may be empty) or ``VIEW:FOLDER`` (its ``pos_*.png`` /
    ``neg_*.png``) -> (view, foreground images, background images).

    Raises:
        ValueError: naming the argument, when it has no view, too many parts, or nothing to read.
    """
    view, sep, rest = text.partition(":")
    if not sep or not view or not rest:
        raise ValueError(f"--strokes {text!r}: expected VIEW:POS.png:NEG.png or VIEW:FOLDER (VIEW: index or name)")
    parts = rest.split(":")
    if len(parts) == 1:
        if not Path(rest).is_dir():
            raise ValueError(f"--strokes {text!r}: {rest} is not a folder; give VIEW:POS.png:NEG.png or VIEW:FOLDER")
        positive, negative = scribble_files(rest)
        if not positive and not negative:
            raise ValueError(f"--strokes {text!r}: folder {rest} has no pos_*.png or neg_*.png")
        return view, [str(p) for p in positive], [str(p) for p in negative]
    if len(parts) != 2:
        raise ValueError(f"--strokes {text!r}: expected VIEW:POS.png:NEG.png (two images, one may be empty), "
                         f"got {len(parts)} after the view")
    positive, negative = ([p] if p else [] for p in parts)
    if not positive and not negative:
        raise ValueError(f"--strokes {text!r}: give at least one image (POS.png or NEG.png)")
    return view, positive, negative


def read_strokes(scene: Scene, views: list[tuple[str, list[str], list[str]]]) -> list[tuple[int, Scribbles]]:
    """The strokes of ``views`` (view index or name, foreground images, background images) on ``scene``'s views,
    resized to its size, one entry per view (a view named twice: its images united)."""
    files: dict[int, tuple[list[str], list[str]]] = {}
    for view, positive, negative in views:
        pos, neg = files.setdefault(scene.view(view), ([], []))
        pos += positive
        neg += negative
    both = len(files) == 1
    return [(v, read_scribbles(pos, neg, view=v, size=scene.size, both=both)) for v, (pos, neg) in files.items()]


def run_select(spec: str, positive: list[str] | None = None, negative: list[str] | None = None, *,
               ref: str | None = None, strokes: list[str] | None = None, scribbles: str | None = None,
               mpi_path: str | None = None, kind: str = "mpi", out: str = "nvos-select", scale: float = 1.0,
               device: str = "cpu",
               cache_dir: str | None = None, select_config: SelectConfig | None = None,
               fit_config=None, postprocess_config: PostprocessConfig | None = None) -> dict[str, Any]:
    """Steps 1-4 of the module docstring; returns a summary (also written to ``out/selection.json``).

    Strokes: ``positive`` / ``negative`` images on view ``ref``, ``strokes`` (``--strokes`` arguments, see
    :func:`parse_view_strokes`) and ``scribbles`` (a folder of per-view subfolders), all together.
    """
    select_config = select_config or SelectConfig()
    t0 = time.perf_counter()
    scene = open_scene(spec, scale, device=device)
    reference = scene.reference if ref is None else scene.view(ref)
    # Read the scribbles before any fitting, so a bad file fails at once.
    views = [parse_view_strokes(s) for s in strokes or []]
    if scribbles:
        views += [(name, *(list(map(str, f)) for f in scribble_files(folder))) for name, folder in
                  view_folders(scribbles)]
    if positive or negative:
        views.insert(0, (str(reference), list(positive or []), list(negative or [])))
    if not views:
        raise ValueError("no strokes given: --pos POS.png --neg NEG.png (on --ref), --strokes VIEW:POS.png:NEG.png, "
                         "or --scribbles DIR")
    stroked = read_strokes(scene, views)
    volume, volume_info = obtain_volume(scene, spec, reference, path=mpi_path, kind=kind, fit_config=fit_config,
                                        scale=scale, cache_dir=cache_dir or default_cache_dir(out), device=device)
    selection = select(volume, [(scene.cameras[v], s) for v, s in stroked], config=select_config,
                       photos=scene.photos(), postprocess_config=postprocess_config)
    selection.cameras, selection.camera_names = list(scene.cameras), list(scene.names)
    out_dir = Path(out)
    selection.save(out_dir / "selection.npz")
    for v, s in stroked:
        name = "scribbles_overlay.png" if len(stroked) == 1 else f"scribbles_overlay_{scene.names[v]}.png"
        write_png(out_dir / name, draw_scribbles(scene.images[v], s))
    for i in tqdm(range(len(scene)), desc="render views", unit="view", disable=not select_config.progress):
        mask, cutout = selection.render(scene.cameras[i], backend=select_config.backend)
        write_png(out_dir / "views" / f"{scene.names[i]}_mask.png", mask)
        write_png(out_dir / "views" / f"{scene.names[i]}_cutout.png", cutout)
    summary = {
        "scene": str(spec), "reference_view": {"index": reference, "name": scene.names[reference]},
        "scribbles": [{"view": str(view), "positive": [str(p) for p in pos], "negative": [str(p) for p in neg]}
                      for view, pos, neg in views],
        "stroked_views": [scene.names[v] for v, _ in stroked],
        "volume": {**volume_info, "shape": list(volume.shape)}, "views": len(scene),
        "selected_voxels": selection.info["selected_voxels"], "timings": selection.info["timings"],
        "seconds": time.perf_counter() - t0,
    }
    write_json(out_dir / "selection.json", summary)
    return summary


def register(subparsers) -> None:
    """Add ``nvos select`` to the CLI."""
    p = subparsers.add_parser(
        "select", help="select an object in your capture from scribbles on one or several views",
        description="Lift foreground / background scribbles drawn on view --ref (--pos, --neg) and on any other "
                    "views (--strokes, --scribbles) into the scene's MPI (fitted once and cached, or --mpi), select "
                    "the object in 3D, and write the selection file, the mask and cut-out of every view, and an "
                    "overlay of the scribbles to --out.")
    p.add_argument("scene", metavar="SCENE", help="capture folder (poses_bounds.npy, cameras_sphere.npz or "
                                                  "transforms.json) or synthetic:PRESET[:SIZE]")
    p.add_argument("--pos", action="append", default=[], metavar="POS.png",
                   help="foreground scribble image drawn on view --ref, at any scale of it (non-black = stroke; "
                        "repeatable)")
    p.add_argument("--neg", action="append", default=[], metavar="NEG.png",
                   help="background scribble image drawn on view --ref, at any scale of it (repeatable)")
    p.add_argument("--strokes", action="append", default=[], metavar="VIEW:POS.png:NEG.png",
                   help="strokes on view VIEW (index or name): VIEW:POS.png:NEG.png (one image may be empty: "
                        "VIEW::NEG.png) or VIEW:FOLDER with pos_*.png / neg_*.png (repeatable)")
    p.add_argument("--scribbles", default=None, metavar="DIR",
                   help="a folder with one subfolder per view, named by the view, holding pos_*.png / neg_*.png")
    add_options(p, _SelectCommand)
    add_options(p, SelectConfig)
    add_energy_options(p)
    add_fit_options(p)

    def run(args) -> int:
        command = from_args(_SelectCommand, args)
        summary = run_select(args.scene, args.pos, args.neg, ref=command.ref, strokes=args.strokes,
                             scribbles=args.scribbles, mpi_path=command.mpi, kind=command.volume,
                             out=command.out, scale=command.scale, device=command.device,
                             cache_dir=command.cache_dir, select_config=from_args(SelectConfig, args),
                             fit_config=fit_config_from_args(args), postprocess_config=energy_from_args(args))
        print(f"selected {summary['selected_voxels']} voxels from views {', '.join(summary['stroked_views'])} "
              f"({summary['volume']['kind']} {summary['volume']['source']}) in {summary['seconds']:.1f} s")
        print(f"wrote {command.out}/selection.npz and {summary['views']} views' masks and cut-outs in "
              f"{command.out}/views/")
        return 0

    p.set_defaults(run=run)

