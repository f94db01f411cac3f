"""Pictures of ``benchmarks/real_eval.py``'s runs: per scene and scribble style, one row of the
reference view with its strokes, ours in the test view (overlay: prediction blue, ground truth
outlined) and its cut-out, and GrabCut's overlay given the same strokes.

    python benchmarks/figures_fitted.py bench-real benchmarks/figures     # after real_eval.py --out bench-real
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np


def strip(pictures: list[Path], height: int, missing: str) -> np.ndarray:
    """(height, W, 3) BGR: the pictures side by side, each scaled to ``height``; ``missing`` says what makes them."""
    tiles = []
    for p in pictures:
        image = cv2.imread(str(p))
        if image is None:
            raise SystemExit(f"{p}: missing; {missing}")
        tiles.append(cv2.resize(image, (round(image.shape[1] * height / image.shape[0]), height),
                                interpolation=cv2.INTER_NEAREST))
    return np.concatenate(tiles, 1)


def stacked(rows: list[np.ndarray]) -> np.ndarray:
    """Rows one above the other, padded on the right to the widest."""
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows], 0)


def write(path: Path, picture: np.ndarray) -> None:
    """``picture`` to ``path`` as PNG, atomically."""
    tmp = path.with_suffix(".tmp.png")
    cv2.imwrite(str(tmp), picture, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    tmp.replace(path)


def row(run: Path, height: int) -> np.ndarray:
    """(height, W, 3) BGR: strokes | ours overlay | ours cut-out | GrabCut overlay."""
    return strip([run / "reference_scribbles.png", run / "ours" / "test_overlay.png", run / "ours" / "test_cutout.png",
                  run / "grabcut" / "test_overlay.png"], height, "run benchmarks/real_eval.py first")


def main() -> int:
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    runs, out = Path(sys.argv[1]), Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    for scene in sorted(p for p in runs.iterdir() if p.is_dir() and p.name != "cache"):
        styles = sorted(p for p in scene.iterdir() if (p / "ours" / "reference_scribbles.png").is_file())
        if not styles:
            continue
        path = out / f"fitted_{scene.name}.png"
        write(path, stacked([row(s / "ours", 141) for s in styles]))
        print(f"wrote {path} ({', '.join(s.name for s in styles)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
