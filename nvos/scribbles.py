"""Foreground / background scribbles on one view: the NVOS file format and a generator.

File format (NVOS): PNG images the size of the view, ``pos_*.png`` for foreground and
``neg_*.png`` for background strokes; any non-black pixel is a scribble. Several files of
one kind are united. Strokes drawn on the photo at another size (the full-size photo, a view
loaded with ``--scale``) are resized to the view when the aspect ratio matches within a pixel
of rounding (:func:`fit_to_size`): max-pooled over each view pixel's footprint when shrinking,
so no stroke vanishes however thin, nearest neighbour when growing.

Generator: human-like strokes from a ground-truth mask, deterministic from a seed. A
foreground stroke is a smooth random walk that stays inside the object eroded by the
brush radius plus a safety margin; background strokes are random walks in the background
eroded the same way, half of them started in a band just outside the object boundary
(where people correct a selection), half anywhere in the background. Each stroke starts
as far as it can from the strokes of its kind drawn before it (among 64 random
candidates), so strokes spread over the object and around it as a person's would.

Styles (``generate_scribbles(..., style=...)``, names in :data:`SCRIBBLE_STYLES`):

- ``generated``: the strokes above (the default; its output for a seed never changes).
- ``outline``: as people draw on a photo: one foreground stroke along the object's medial axis
  (the longest path, by a double Dijkstra sweep, along the Zhang-Suen skeleton of the largest
  component of the mask eroded by the brush; for a round blob, whose skeleton is about a point,
  its longest chord along the principal axis through its deepest pixel) and one loop around the object in the background
  (the outer contour of the mask dilated by 2-4 brush widths, the seed picks the margin;
  stretches on the image border are left out, so a loop around an object that touches the
  border is open there).
- ``sparse``: one short foreground stroke deep inside the object and one short background
  stroke started just outside it, each about a tenth of the image's short side.

Every style draws with the same brush (default ≈ 1 % of the image diagonal), is deterministic
from its seed, and clips its strokes: foreground only inside the mask, background only outside
it, never both.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .io_utils import imread, to_uint8, write_png

#: Scribble styles of :func:`generate_scribbles` (module docstring).
SCRIBBLE_STYLES = ("generated", "outline", "sparse")

FG_COLOR = (40, 90, 255)  # RGB blue
BG_COLOR = (255, 50, 40)  # RGB red


@dataclass
class Scribbles:
    """Scribble masks on one view.

    Attributes:
        positive: (H, W) bool foreground strokes.
        negative: (H, W) bool background strokes.
        view: index of the view they were drawn on.
    """

    positive: np.ndarray
    negative: np.ndarray
    view: int = 0

    def __post_init__(self) -> None:
        self.positive = np.asarray(self.positive, dtype=bool)
        self.negative = np.asarray(self.negative, dtype=bool)
        if self.positive.ndim != 2 or self.positive.shape != self.negative.shape:
            raise ValueError(
                f"scribbles must be two (H, W) masks of one size, got positive {self.positive.shape} "
                f"and negative {self.negative.shape}"
            )

    @property
    def size(self) -> tuple[int, int]:
        return self.positive.shape  # type: ignore[return-value]

    def check(self, size: tuple[int, int], *, both: bool = True) -> None:
        """Raise a clear ``ValueError`` unless these scribbles can drive a selection in a view of ``size``
        (``both``: on their own, with strokes of both kinds; else as one of several views, with a stroke
        of either kind)."""
        if self.size != tuple(size):
            raise ValueError(f"scribble images are {self.size[0]}x{self.size[1]} (HxW) but the view is "
                             f"{size[0]}x{size[1]}")
        if not both and not (self.positive.any() or self.negative.any()):
            raise ValueError("the scribbles of this view are empty: draw at least one stroke")
        if both and not self.positive.any():
            raise ValueError("the foreground scribbles are empty: draw at least one foreground (pos) stroke")
        if both and not self.negative.any():
            raise ValueError("the background scribbles are empty: draw at least one background (neg) stroke")
        both = self.positive & self.negative
        if both.any():
            raise ValueError(f"{int(both.sum())} pixels are marked both foreground and background")

    def fenced_off(self) -> np.ndarray:
        """(H, W) bool: pixels that background strokes fence off from every foreground stroke.

        The regions left between the background strokes (4-connected, the image border closing
        them) that hold no foreground stroke: what a loop drawn around the object leaves outside
        it. Empty when the background strokes enclose nothing (open strokes).
        """
        free = (~self.negative).astype(np.uint8)
        _, regions = cv2.connectedComponents(free, connectivity=4)
        inside = np.unique(regions[self.positive])
        return (regions > 0) & ~np.isin(regions, inside)

    def with_fenced_background(self, most: int, seed: int = 0, fenced: np.ndarray | None = None) -> Scribbles:
        """These scribbles with up to ``most`` pixels of :meth:`fenced_off` (or of ``fenced``, when
        the caller has it already) added as background (a seeded random sample, so the strokes that
        were drawn keep their weight)."""
        ys, xs = np.nonzero(self.fenced_off() if fenced is None else fenced)
        if len(ys) == 0:
            return self
        pick = np.random.default_rng(seed).choice(len(ys), size=min(most, len(ys)), replace=False)
        negative = self.negative.copy()
        negative[ys[pick], xs[pick]] = True
        return Scribbles(self.positive, negative, self.view)


# ---------------------------------------------------------------- files


def read_mask_image(path: str | os.PathLike) -> np.ndarray:
    """(H, W) bool: the non-black pixels of an image file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"scribble image {path} does not exist")
    image = imread(path, "scribble image")
    if image.ndim == 3:
        if image.shape[2] == 4:  # a painted layer: transparent pixels are not strokes
            return (image[..., :3].max(axis=2) > 0) & (image[..., 3] > 0)
        return image.max(axis=2) > 0
    return image > 0


def same_aspect(shape: tuple[int, int], size: tuple[int, int]) -> bool:
    """Whether an image of ``shape`` (H, W) scaled by one factor gives ``size`` within a pixel of rounding."""
    (h, w), (th, tw) = shape, size
    low = max((th - 1) / h, (tw - 1) / w)
    high = min((th + 1) / h, (tw + 1) / w)
    return low <= high


def fit_to_size(mask: np.ndarray, size: tuple[int, int], name: str = "scribble image") -> np.ndarray:
    """(H, W) bool: ``mask`` resized to ``size`` = (H, W), keeping every stroke.

    Shrinking an axis max-pools each output pixel's footprint (every input pixel falls in exactly
    one output pixel, so a stroke thinner than an output pixel still marks it); growing one takes
    the nearest input pixel. Raises ``ValueError`` (naming ``name``, both sizes) when the aspect
    ratios differ by more than a pixel of rounding at ``size``.
    """
    mask = np.asarray(mask, dtype=bool)
    h, w = mask.shape
    th, tw = (int(n) for n in size)
    if (h, w) == (th, tw):
        return mask
    if not same_aspect((h, w), (th, tw)):
        raise ValueError(f"{name} is {h}x{w} (HxW) but the view is {th}x{tw}, and not the same aspect ratio: "
                         f"draw the strokes on the view's image (at any scale of it)")

    def axis(m: np.ndarray, n: int, target: int, ax: int) -> np.ndarray:
        if target < n:  # max-pool: output pixel i covers input pixels [i*n/target, (i+1)*n/target)
            return np.logical_or.reduceat(m, (np.arange(target) * n) // target, axis=ax)
        if target > n:  # nearest neighbour of each output pixel's centre
            return np.take(m, ((np.arange(target) + 0.5) * n / target).astype(np.int64), axis=ax)
        return m

    return axis(axis(mask, h, th, 0), w, tw, 1)


def read_scribbles(positive: list[str | os.PathLike], negative: list[str | os.PathLike], view: int = 0,
                   size: tuple[int, int] | None = None, *, both: bool = True) -> Scribbles:
    """Read and unite foreground and background scribble images; check them against ``size``.

    With ``size``, images of another size but the view's aspect ratio are resized to it
    (:func:`fit_to_size`); another aspect ratio is a ``ValueError`` naming the file and both sizes.
    ``both=False``: one of several views, which may carry strokes of one kind only (``size`` needed).
    """
    if both and not positive:
        raise ValueError("no foreground scribble image given (pos_*.png)")
    if both and not negative:
        raise ValueError("no background scribble image given (neg_*.png)")
    if not positive and not negative:
        raise ValueError("no scribble image given for this view (pos_*.png or neg_*.png)")
    if not both and size is None:
        raise ValueError("reading one kind of strokes needs the view's size")

    def unite(paths):
        if not paths:
            return np.zeros(size, bool)
        masks = [(Path(p), read_mask_image(p)) for p in paths]
        if size is not None:
            masks = [(p, fit_to_size(m, size, f"scribble image {p}")) for p, m in masks]
        shape = masks[0][1].shape
        for p, m in masks:
            if m.shape != shape:
                raise ValueError(f"scribble image {p} is {m.shape} but {masks[0][0]} is {shape}")
        return np.logical_or.reduce([m for _, m in masks])

    pos, neg = unite(positive), unite(negative)
    if pos.shape != neg.shape:
        raise ValueError(f"scribble images {positive[0]} ({pos.shape}) and {negative[0]} ({neg.shape}) differ in size")
    scribbles = Scribbles(pos, neg, view)
    if size is not None:
        scribbles.check(size, both=both)
    return scribbles


def scribble_files(folder: str | os.PathLike) -> tuple[list[Path], list[Path]]:
    """The ``pos_*.png`` and ``neg_*.png`` of an NVOS scribble folder, sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"scribble folder {folder} does not exist")
    return sorted(folder.glob("pos_*.png")), sorted(folder.glob("neg_*.png"))


def read_scribble_folder(folder: str | os.PathLike, view: int = 0, size: tuple[int, int] | None = None, *,
                         both: bool = True) -> Scribbles:
    """Read the ``pos_*.png`` and ``neg_*.png`` of an NVOS scribble folder (checked against and resized to
    ``size`` as in :func:`read_scribbles`)."""
    return read_scribbles(*scribble_files(folder), view, size, both=both)


def view_folders(folder: str | os.PathLike) -> list[tuple[str, Path]]:
    """The views of a scribble folder of several views: (view name, its folder) per subfolder that holds
    ``pos_*.png`` or ``neg_*.png``, sorted by name (e.g. ``strokes/image012/pos_0.png``,
    ``strokes/image004/neg_0.png``)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"scribble folder {folder} does not exist")
    views = [(d.name, d) for d in sorted(folder.iterdir()) if d.is_dir() and any(scribble_files(d))]
    if not views:
        raise ValueError(f"scribble folder {folder} has no view subfolders with pos_*.png / neg_*.png")
    return views


def write_scribbles(folder: str | os.PathLike, scribbles: Scribbles, name: str = "0") -> tuple[Path, Path]:
    """Write ``pos_<name>.png`` and ``neg_<name>.png`` (white strokes on black)."""
    folder = Path(folder)
    pos = write_png(folder / f"pos_{name}.png", scribbles.positive.astype(np.uint8) * 255)
    neg = write_png(folder / f"neg_{name}.png", scribbles.negative.astype(np.uint8) * 255)
    return pos, neg


# ---------------------------------------------------------------- generator


def generate_scribbles(mask: np.ndarray, seed: int = 0, *, foreground_strokes: int = 3,
                       background_strokes: int = 6, brush: int | None = None, view: int = 0,
                       style: str = "generated") -> Scribbles:
    """Human-like scribbles from a ground-truth mask (see the module docstring).

    Args:
        mask: (H, W) bool object mask on the view.
        seed: makes the strokes reproducible.
        foreground_strokes, background_strokes: number of strokes of each kind (``generated`` only;
            ``outline`` and ``sparse`` draw one stroke of each kind).
        brush: stroke radius in pixels (default ≈ 1 % of the image diagonal, at least 1).
        view: the view index stored with the scribbles.
        style: one of :data:`SCRIBBLE_STYLES`.

    Raises:
        ValueError: an unknown style, a mask that is not (H, W), empty, or covers (nearly) the
            whole image.
    """
    if style not in SCRIBBLE_STYLES:
        raise ValueError(f"unknown scribble style {style!r}; choose from {', '.join(SCRIBBLE_STYLES)}")
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got {mask.shape}")
    if not mask.any():
        raise ValueError("mask is empty: cannot place foreground scribbles")
    h, w = mask.shape
    brush = brush if brush is not None else default_brush((h, w))
    rng = np.random.default_rng(seed)
    if style == "outline":
        return _outline(mask, rng, brush, view)
    if style == "sparse":
        return _sparse(mask, rng, brush, view)
    keep_out = 2 * brush + 1
    fg_region = erode(mask, keep_out)
    if not fg_region.any():  # a thin object: stay on its medial pixels
        fg_region = erode(mask, 1) if erode(mask, 1).any() else mask
    bg_region = erode(~mask, keep_out)
    if not bg_region.any():
        raise ValueError("mask covers (nearly) the whole image: no room for background scribbles")
    distance = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
    band = bg_region & (distance < keep_out + 0.08 * min(h, w))
    step = max(1.0, 0.025 * min(h, w))
    length = max(4, round(0.2 * min(h, w) / step))  # strokes about a fifth of the image's short side
    positive = np.zeros((h, w), np.uint8)
    negative = np.zeros((h, w), np.uint8)
    for _ in range(foreground_strokes):
        _draw(positive, _walk(_spread_start(fg_region, positive, rng), fg_region, rng, step, length), brush)
    for k in range(background_strokes):
        starts = band if (k % 2 == 0 and band.any()) else bg_region
        _draw(negative, _walk(_spread_start(starts, negative, rng), bg_region, rng, step, 2 * length), brush)
    positive_mask = positive > 0
    return Scribbles(positive_mask, (negative > 0) & ~positive_mask, view)


def _no_room() -> ValueError:
    return ValueError("mask covers (nearly) the whole image: no room for background scribbles")


def _finish(positive: np.ndarray, negative: np.ndarray, mask: np.ndarray, view: int) -> Scribbles:
    """Clip drawn strokes: foreground inside the mask, background outside it and off the foreground."""
    fg = (positive > 0) & mask
    bg = (negative > 0) & ~mask & ~fg
    if not bg.any():
        raise _no_room()
    return Scribbles(fg, bg, view)


def _outline(mask: np.ndarray, rng: np.random.Generator, brush: int, view: int) -> Scribbles:
    """The ``outline`` style: a medial-axis stroke inside, a loop around outside (module docstring)."""
    h, w = mask.shape
    if not erode(~mask, brush).any():
        raise _no_room()
    width = 2 * brush + 1
    margin = int(round(rng.uniform(2.0, 4.0) * width))
    positive = medial_stroke(mask, brush)
    negative = np.zeros((h, w), np.uint8)
    for pad in (margin, width, brush + 1):  # smaller margins only when the loop would leave the image
        for run in _loop_runs(dilate(mask, pad)):
            _draw(negative, run, brush)
        if (negative.astype(bool) & ~mask).any():
            break
    return _finish(positive, negative, mask, view)


def default_brush(size: tuple[int, int]) -> int:
    """The generator's brush radius for a view of ``size`` (H, W): about 1 % of its diagonal, at least 1."""
    return max(1, round(0.01 * np.hypot(*size)))


def medial_stroke(region: np.ndarray, brush: int) -> np.ndarray:
    """(H, W) bool: one stroke of radius ``brush`` along the medial axis of ``region``'s largest component
    (the longest skeleton path of the component eroded by the brush, so the stroke stays inside;
    :func:`_medial_stroke`), clipped to ``region``: the ``outline`` style's foreground stroke, and a
    corrective stroke inside a missed or false region (:mod:`nvos.corrections`)."""
    region = np.asarray(region, dtype=bool)
    canvas = np.zeros(region.shape, np.uint8)
    inner = next((m for m in (erode(region, brush + 1), erode(region, 1)) if m.any()), region)
    _draw(canvas, _medial_stroke(largest_component(inner)), brush)
    return (canvas > 0) & region


def _sparse(mask: np.ndarray, rng: np.random.Generator, brush: int, view: int) -> Scribbles:
    """The ``sparse`` style: one short stroke deep inside the object, one just outside it."""
    h, w = mask.shape
    keep_out = 2 * brush + 1
    fg_region = erode(mask, keep_out)
    if not fg_region.any():
        fg_region = erode(mask, 1) if erode(mask, 1).any() else mask
    bg_region = erode(~mask, keep_out)
    if not bg_region.any():
        bg_region = erode(~mask, brush)
        if not bg_region.any():
            raise _no_room()
    step = max(1.0, 0.025 * min(h, w))
    length = max(2, round(0.1 * min(h, w) / step))  # about a tenth of the image's short side
    depth = cv2.distanceTransform(np.pad(fg_region, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
    deep = fg_region & (depth >= 0.5 * depth.max())  # start well inside, so the stroke has room
    distance = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
    near = bg_region & (distance < keep_out + 0.1 * min(h, w))
    band = near & (distance < keep_out + 0.05 * min(h, w))
    near, band = (near if near.any() else bg_region), (band if band.any() else bg_region)
    positive = np.zeros((h, w), np.uint8)
    negative = np.zeros((h, w), np.uint8)
    _draw(positive, _longest_walk(_spread_start(deep, positive, rng), fg_region, rng, step, length), brush)
    _draw(negative, _longest_walk(_spread_start(band, negative, rng), near, rng, step, length), brush)
    return _finish(positive, negative, mask, view)


def _longest_walk(start, region, rng, step, length, tries: int = 8) -> np.ndarray:
    """The longest of a few walks from ``start`` (in a narrow region one walk may stop at once)."""
    return max((_walk(start, region, rng, step, length) for _ in range(tries)), key=len)


def dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """(H, W) bool: ``mask`` dilated by a disc of ``radius`` pixels."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(mask.astype(np.uint8), kernel) > 0


def largest_component(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: the largest 8-connected component of ``mask`` (``mask`` itself when it has one or none)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask
    return labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


def _skeleton(mask: np.ndarray) -> np.ndarray:
    """Zhang-Suen thinning: the 8-connected, one-pixel-wide medial axis of ``mask``."""
    ys, xs = np.nonzero(mask)
    y0, x0 = ys.min(), xs.min()
    img = np.pad(mask[y0 : ys.max() + 1, x0 : xs.max() + 1], 1).astype(np.uint8)
    while True:
        changed = False
        for sub in (0, 1):
            # Neighbours P2..P9, clockwise from north.
            p = [img[:-2, 1:-1], img[:-2, 2:], img[1:-1, 2:], img[2:, 2:],
                 img[2:, 1:-1], img[2:, :-2], img[1:-1, :-2], img[:-2, :-2]]
            count = sum(q.astype(np.int32) for q in p)
            transitions = sum(((p[i] == 0) & (p[(i + 1) % 8] == 1)).astype(np.int32) for i in range(8))
            n, e, s, wst = p[0], p[2], p[4], p[6]
            if sub == 0:
                side = ((n & e & s) == 0) & ((e & s & wst) == 0)
            else:
                side = ((n & e & wst) == 0) & ((n & s & wst) == 0)
            remove = (img[1:-1, 1:-1] == 1) & (count >= 2) & (count <= 6) & (transitions == 1) & side
            if remove.any():
                img[1:-1, 1:-1][remove] = 0
                changed = True
        if not changed:
            break
    out = np.zeros_like(mask, dtype=bool)
    core = img[1:-1, 1:-1] > 0
    out[y0 : y0 + core.shape[0], x0 : x0 + core.shape[1]] = core
    return out


def _medial_stroke(mask: np.ndarray) -> np.ndarray:
    """(N, 2) int32 x, y: the skeleton's longest path; for a round blob, whose skeleton is about a
    point, the blob's longest chord along its principal axis through its deepest pixel instead."""
    path = _medial_path(mask)
    reach = np.sqrt(mask.sum() / np.pi)  # the radius of a disk of this area
    if len(path) >= reach:
        return path
    m = cv2.moments(mask.astype(np.uint8), binaryImage=True)
    angle = 0.5 * np.arctan2(2 * m["mu11"], m["mu20"] - m["mu02"])
    direction = np.array([np.cos(angle), np.sin(angle)])
    depth = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
    y, x = np.unravel_index(int(np.argmax(depth)), mask.shape)
    h, w = mask.shape
    ends = []
    for sign in (-1, 1):
        t = 0
        while True:
            q = np.round(np.array([x, y]) + sign * (t + 1) * direction).astype(int)
            if not (0 <= q[0] < w and 0 <= q[1] < h and mask[q[1], q[0]]):
                break
            t += 1
        ends.append(np.round(np.array([x, y]) + sign * t * direction).astype(np.int32))
    chord = np.stack(ends)
    return chord if np.hypot(*(chord[1] - chord[0])) + 1 > len(path) else path


def _medial_path(mask: np.ndarray) -> np.ndarray:
    """(N, 2) int32 x, y: a longest path along the skeleton of ``mask`` (double Dijkstra sweep)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components, dijkstra

    ys, xs = np.nonzero(_skeleton(mask))
    if len(ys) == 0:  # thinning erases some tiny blobs (a 2x2 square): their deepest pixel
        depth = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
        y, x = np.unravel_index(int(np.argmax(depth)), mask.shape)
        return np.array([[x, y]], np.int32)
    index = -np.ones(mask.shape, np.int64)
    index[ys, xs] = np.arange(len(ys))
    h, w = mask.shape
    rows, cols, weights = [], [], []
    for dy, dx in ((0, 1), (1, -1), (1, 0), (1, 1)):  # each 8-neighbour pair once
        ny, nx = ys + dy, xs + dx
        ok = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
        j = np.full(len(ys), -1, np.int64)
        j[ok] = index[ny[ok], nx[ok]]
        ok = j >= 0
        rows.append(np.nonzero(ok)[0])
        cols.append(j[ok])
        weights.append(np.full(int(ok.sum()), np.hypot(dy, dx)))
    n = len(ys)
    graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    _, labels = connected_components(graph, directed=False)
    keep = np.nonzero(labels == np.bincount(labels).argmax())[0]
    graph = graph[keep][:, keep]
    far = dijkstra(graph, directed=False, indices=0)
    a = int(np.argmax(far))
    far, previous = dijkstra(graph, directed=False, indices=a, return_predecessors=True)
    path = [int(np.argmax(far))]
    while path[-1] != a:
        path.append(int(previous[path[-1]]))
    nodes = keep[np.array(path[::-1])]
    return np.stack([xs[nodes], ys[nodes]], axis=1).astype(np.int32)


def _loop_runs(region: np.ndarray) -> list[np.ndarray]:
    """The outer contour of ``region``'s largest blob as polylines, without its stretches on the image border."""
    contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return []
    loop = max(contours, key=cv2.contourArea).reshape(-1, 2)
    h, w = region.shape
    on_border = (loop[:, 0] == 0) | (loop[:, 1] == 0) | (loop[:, 0] == w - 1) | (loop[:, 1] == h - 1)
    if not on_border.any():
        return [np.concatenate([loop, loop[:1]]).astype(np.int32)]  # closed
    loop, on_border = np.roll(loop, -int(np.argmax(on_border)), 0), np.roll(on_border, -int(np.argmax(on_border)))
    runs, start = [], None
    for i, border in enumerate([*on_border, True]):
        if not border and start is None:
            start = i
        elif border and start is not None:
            runs.append(loop[start:i].astype(np.int32))
            start = None
    return runs


def erode(mask: np.ndarray, radius: int) -> np.ndarray:
    """(H, W) bool: ``mask`` eroded by a disc of ``radius`` pixels (outside the image counts as outside the mask)."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.erode(mask.astype(np.uint8), kernel, borderValue=0) > 0


def _spread_start(starts: np.ndarray, drawn: np.ndarray, rng: np.random.Generator, candidates: int = 64):
    """A start pixel in ``starts`` far from the strokes drawn so far: people spread their strokes."""
    ys, xs = np.nonzero(starts)
    pick = rng.choice(len(ys), size=min(candidates, len(ys)), replace=False)
    if not drawn.any():
        return np.array([xs[pick[0]], ys[pick[0]]], dtype=np.float64)
    far = cv2.distanceTransform((drawn == 0).astype(np.uint8), cv2.DIST_L2, 3)
    best = pick[np.argmax(far[ys[pick], xs[pick]])]
    return np.array([xs[best], ys[best]], dtype=np.float64)


def _walk(start: np.ndarray, region: np.ndarray, rng: np.random.Generator, step: float, length: int) -> np.ndarray:
    """A smooth random walk from ``start`` that stops before leaving ``region``."""
    p = start.copy()
    heading = rng.uniform(0, 2 * np.pi)
    points = [p.copy()]
    h, w = region.shape
    for _ in range(length):
        for _attempt in range(8):
            turn = heading + rng.normal(0, 0.35)
            q = p + step * np.array([np.cos(turn), np.sin(turn)])
            x, y = round(q[0]), round(q[1])
            if 0 <= x < w and 0 <= y < h and region[y, x]:
                p, heading = q, turn
                points.append(p.copy())
                break
            heading += np.pi / 2 * rng.choice([-1, 1])
        else:
            break
    return np.round(np.array(points)).astype(np.int32)


def _draw(canvas: np.ndarray, points: np.ndarray, brush: int) -> None:
    cv2.polylines(canvas, [points.reshape(-1, 1, 2)], isClosed=False, color=255, thickness=2 * brush + 1)
    cv2.circle(canvas, (int(points[0, 0]), int(points[0, 1])), brush, 255, -1)


def draw_scribbles(image: np.ndarray, scribbles: Scribbles) -> np.ndarray:
    """(H, W, 3) uint8 RGB: ``image`` (float [0, 1] or uint8) with fg strokes blue and bg strokes red."""
    out = to_uint8(image).copy()
    out[scribbles.positive] = FG_COLOR
    out[scribbles.negative] = BG_COLOR
    return out
