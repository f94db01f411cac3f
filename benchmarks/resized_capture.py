"""A capture resized once and written as an IDR / NeuS folder, so a device run carries the size it reads.

A device call carries at most 64 MiB of data; DTU scan 24 at 1600×1200 is 36 MB, and the paper-size runs
read it at ×0.5 anyway. This reads any capture nvos loads (``nvos.io.open_scene``) at ``--scale`` and
writes ``cameras_sphere.npz`` (``world_mat_i`` = the scaled camera's ``K [R | t]``, ``scale_mat_i`` = identity:
the same projections as the loader made), ``images/NAME.jpg`` (JPEG quality 95, 4:4:4) and, where the
capture has masks, ``mask/NAME.png`` (0 / 255). The copy keeps the view names, so the default reference and
test views stay the same. Read it at scale 1, with ``real_eval.py --stored-scale`` naming the factor:

    python benchmarks/resized_capture.py ../shared/data/dtu/scan24 --scale 0.5 --out copy/dtu/scan24
    python benchmarks/real_eval.py --paper --data copy --stored-scale 0.5 --scenes dtu_scan24 ...
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from nvos.io import open_scene  # noqa: E402
from nvos.io_utils import atomic_write, to_uint8, write_png  # noqa: E402


def write_idr(scene, out: Path) -> None:
    """``scene``'s views, cameras and masks as an IDR / NeuS folder at ``out`` (module docstring)."""
    (out / "images").mkdir(parents=True, exist_ok=True)
    cameras = {}
    for i, (name, camera, image) in enumerate(zip(scene.names, scene.cameras, scene.images, strict=True)):
        world = np.eye(4)
        world[:3] = camera.K @ np.hstack([camera.R, camera.t[:, None]])
        cameras[f"world_mat_{i}"], cameras[f"scale_mat_{i}"] = world, np.eye(4)
        bgr = cv2.cvtColor(to_uint8(image), cv2.COLOR_RGB2BGR)
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                              cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444])
        if not ok:
            raise RuntimeError(f"could not encode view {name}")
        atomic_write(out / "images" / f"{name}.jpg", lambda tmp, data=data: tmp.write_bytes(data.tobytes()))
        if scene.masks is not None:
            write_png(out / "mask" / f"{name}.png", scene.masks[i])  # bool: 0 / 255
    atomic_write(out / "cameras_sphere.npz", lambda tmp: np.savez(tmp, **cameras))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("capture", help="a capture folder nvos reads")
    p.add_argument("--scale", type=float, required=True, help="resize factor")
    p.add_argument("--out", required=True, help="the new folder (must not exist)")
    args = p.parse_args()
    out = Path(args.out)
    if out.exists():
        raise SystemExit(f"--out {out} exists: choose a new folder (nothing is overwritten)")
    scene = open_scene(args.capture, args.scale)
    write_idr(scene, out)
    print(f"wrote {len(scene.names)} views of {scene.images.shape[2]}x{scene.images.shape[1]} to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
