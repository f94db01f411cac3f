"""Scribble files (NVOS format) and the scribble generator."""

import hashlib

import cv2
import numpy as np
import pytest

from nvos.scribbles import (
    SCRIBBLE_STYLES,
    Scribbles,
    fit_to_size,
    generate_scribbles,
    read_scribble_folder,
    read_scribbles,
    write_scribbles,
)


def _disk(h=60, w=80, c=(40, 30), r=15):
    v, u = np.mgrid[0:h, 0:w]
    return (u - c[0]) ** 2 + (v - c[1]) ** 2 < r * r


def test_generator_is_deterministic_and_human_like():
    mask = _disk()
    a, b = generate_scribbles(mask, seed=4), generate_scribbles(mask, seed=4)
    c = generate_scribbles(mask, seed=5)
    assert np.array_equal(a.positive, b.positive) and np.array_equal(a.negative, b.negative)
    assert not np.array_equal(a.positive, c.positive)
    assert a.positive.any() and a.negative.any()
    assert not (a.positive & ~mask).any(), "foreground strokes stay inside the object"
    assert not (a.negative & mask).any(), "background strokes stay outside the object"
    # Some background strokes come near the boundary.
    dist = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
    assert dist[a.negative].min() < 10
    # Strokes, not dots: each kind covers a good number of pixels.
    assert a.positive.sum() > 30 and a.negative.sum() > 60


def test_generator_errors():
    with pytest.raises(ValueError, match="mask is empty"):
        generate_scribbles(np.zeros((10, 10), bool))
    with pytest.raises(ValueError, match="no room for background"):
        generate_scribbles(np.ones((10, 10), bool))


def test_roundtrip_nvos_format(tmp_path):
    s = generate_scribbles(_disk(), seed=1)
    write_scribbles(tmp_path, s)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["neg_0.png", "pos_0.png"]
    back = read_scribble_folder(tmp_path, size=(60, 80))
    assert np.array_equal(back.positive, s.positive) and np.array_equal(back.negative, s.negative)


def test_any_non_black_pixel_is_a_scribble_and_files_unite(tmp_path):
    a = np.zeros((6, 8, 3), np.uint8)
    a[1, 2] = (0, 0, 3)  # dark but not black
    b = np.zeros((6, 8), np.uint8)
    b[4, 5] = 255
    cv2.imwrite(str(tmp_path / "pos_a.png"), a)
    cv2.imwrite(str(tmp_path / "pos_b.png"), b)
    neg = np.zeros((6, 8), np.uint8)
    neg[0, 0] = 9
    cv2.imwrite(str(tmp_path / "neg_0.png"), neg)
    s = read_scribble_folder(tmp_path)
    assert s.positive.sum() == 2 and s.positive[1, 2] and s.positive[4, 5] and s.negative[0, 0]


def test_bad_scribbles_are_clear_errors(tmp_path):
    pos = np.zeros((6, 8), np.uint8)
    pos[2, 2] = 255
    cv2.imwrite(str(tmp_path / "pos.png"), pos)
    cv2.imwrite(str(tmp_path / "neg.png"), pos[::-1].copy())
    cv2.imwrite(str(tmp_path / "empty.png"), np.zeros((6, 8), np.uint8))
    cv2.imwrite(str(tmp_path / "small.png"), pos[:4])
    (tmp_path / "broken.png").write_bytes(b"not a png at all")
    with pytest.raises(ValueError, match=r"small.png is 4x8 \(HxW\) but the view is 6x8, and not the same aspect"):
        read_scribbles([tmp_path / "small.png"], [tmp_path / "neg.png"], size=(6, 8))
    with pytest.raises(ValueError, match="foreground scribbles are empty"):
        read_scribbles([tmp_path / "empty.png"], [tmp_path / "neg.png"], size=(6, 8))
    with pytest.raises(ValueError, match="broken.png is not a readable image"):
        read_scribbles([tmp_path / "broken.png"], [tmp_path / "neg.png"])
    with pytest.raises(FileNotFoundError, match="missing.png does not exist"):
        read_scribbles([tmp_path / "missing.png"], [tmp_path / "neg.png"])
    with pytest.raises(ValueError, match="marked both foreground and background"):
        read_scribbles([tmp_path / "pos.png"], [tmp_path / "pos.png"], size=(6, 8))
    with pytest.raises(ValueError, match="no foreground scribble image"):
        read_scribbles([], [tmp_path / "neg.png"])
    with pytest.raises(ValueError, match="one size"):
        Scribbles(np.zeros((2, 3)), np.zeros((3, 2)))


# ---------------------------------------------------------------- styles


def _ellipse(h=120, w=200):
    m = np.zeros((h, w), np.uint8)
    cv2.ellipse(m, (100, 60), (70, 15), 20, 0, 360, 1, -1)
    return m > 0


def _ell_shape(h=120, w=200):
    m = np.zeros((h, w), bool)
    m[20:100, 30:50] = True
    m[80:100, 30:150] = True
    return m


def _two_blobs():
    return _disk(80, 120, (30, 40), 12) | _disk(80, 120, (85, 40), 16)


MASKS = {"disk": _disk, "at_border": lambda: _disk(c=(5, 30), r=20), "ellipse": _ellipse, "L": _ell_shape,
         "two_blobs": _two_blobs, "tiny": lambda: np.pad(np.ones((2, 2), bool), 10)}


def _components(mask):
    return cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)[0] - 1


def test_generated_style_is_the_default_and_its_output_never_changes():
    mask = _disk()
    a, b = generate_scribbles(mask, 4), generate_scribbles(mask, 4, style="generated")
    assert np.array_equal(a.positive, b.positive) and np.array_equal(a.negative, b.negative)
    # Pinned: the strokes of seed 4 before styles existed (results and benchmarks depend on them).
    digest = hashlib.sha1(np.packbits(a.positive).tobytes() + np.packbits(a.negative).tobytes()).hexdigest()
    assert digest == "eebdea49cb5ded1e3d06e8aecdf208ae0e934b67"
    assert SCRIBBLE_STYLES == ("generated", "outline", "sparse")


@pytest.mark.parametrize("style", SCRIBBLE_STYLES)
@pytest.mark.parametrize("shape", sorted(MASKS))
def test_every_style_is_seeded_and_stays_on_its_side(style, shape):
    mask = MASKS[shape]()
    a, b = generate_scribbles(mask, 3, style=style, view=2), generate_scribbles(mask, 3, style=style, view=2)
    assert np.array_equal(a.positive, b.positive) and np.array_equal(a.negative, b.negative)
    assert a.view == 2 and a.positive.any() and a.negative.any()
    if not (style == "generated" and shape == "tiny"):  # generated's thin-object fallback predates the styles
        assert not (a.positive & ~mask).any(), "foreground strokes stay inside the object"
    assert not (a.negative & mask).any(), "background strokes stay outside the object"
    assert not (a.positive & a.negative).any()
    a.check(mask.shape)


def test_outline_is_a_medial_stroke_and_a_loop_around_the_object():
    mask = _ell_shape()  # arms 80 and 120 px long, 20 px wide; brush 2
    s = generate_scribbles(mask, 0, style="outline")
    assert _components(s.positive) == 1 and _components(s.negative) == 1
    ys, xs = np.nonzero(s.positive)
    assert ys.max() - ys.min() > 50 and xs.max() - xs.min() > 80, "the stroke runs along both arms"
    # The stroke follows the medial axis: every stroke pixel is well inside the 20 px wide arms.
    depth = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
    assert depth[s.positive].min() >= 5
    # The loop is closed around the object and never touches it.
    outside = np.pad(~s.negative, 1).astype(np.uint8)
    cv2.floodFill(outside, None, (0, 0), 2)
    assert (outside[1:-1, 1:-1][mask] == 1).all(), "the object lies inside the loop"
    gap = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
    assert gap[s.negative].min() > 2
    # The seed picks the loop's margin.
    assert not np.array_equal(s.negative, generate_scribbles(mask, 1, style="outline").negative)


def test_outline_of_a_round_object_is_a_chord_and_at_the_border_an_open_loop():
    mask = _disk(c=(5, 30), r=20)  # cut by the left image border
    s = generate_scribbles(mask, 0, style="outline")
    ys, xs = np.nonzero(s.positive)
    assert max(np.ptp(ys), np.ptp(xs)) > 20, "a stroke across the blob, not a dot at its centre"
    assert mask[11:50, 0].all() and not s.negative[11:50, 0].any(), "no stroke along the image border"
    assert s.negative[:, 1:5].any(), "the loop reaches the border on both sides"


def test_sparse_is_one_short_stroke_of_each_kind_near_the_object():
    mask = _ellipse()
    for seed in range(4):
        s = generate_scribbles(mask, seed, style="sparse")
        assert _components(s.positive) == 1 and _components(s.negative) == 1
        for stroke in (s.positive, s.negative):
            ys, xs = np.nonzero(stroke)
            extent = np.hypot(np.ptp(ys), np.ptp(xs))
            assert 4 < extent < 0.1 * 120 + 2 * 5 + 2, "about a tenth of the short side, plus the brush"
        gap = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
        assert gap[s.negative].min() < 0.05 * 120 + 6, "the background stroke starts near the object"
    a, b = (generate_scribbles(mask, k, style="sparse") for k in (0, 1))
    assert not np.array_equal(a.positive, b.positive)


@pytest.mark.parametrize("style", SCRIBBLE_STYLES)
def test_style_errors(style):
    with pytest.raises(ValueError, match="mask is empty"):
        generate_scribbles(np.zeros((10, 10), bool), style=style)
    with pytest.raises(ValueError, match="no room for background"):
        generate_scribbles(np.ones((10, 10), bool), style=style)
    with pytest.raises(ValueError, match="must be \\(H, W\\)"):
        generate_scribbles(np.ones((2, 10, 10), bool), style=style)


def test_unknown_style_names_the_valid_ones():
    with pytest.raises(ValueError, match="unknown scribble style 'dots'; choose from generated, outline, sparse"):
        generate_scribbles(_disk(), style="dots")


# ---------------------------------------------------------------- strokes drawn at another scale


def test_strokes_on_the_full_size_photo_shrink_to_any_scale_keeping_every_stroke(tmp_path):
    full = (600, 800)
    pos, neg = np.zeros(full, np.uint8), np.zeros(full, np.uint8)
    pos[100:400, 300] = 255  # a one-pixel-wide stroke
    pos[550, 20] = 255  # a single dab
    neg[10:20, 700:760] = 255
    cv2.imwrite(str(tmp_path / "pos_0.png"), pos)
    cv2.imwrite(str(tmp_path / "neg_0.png"), neg)
    for scale in (0.5, 0.37, 0.1, 0.013):  # view sizes as the loaders round them
        size = (round(600 * scale), round(800 * scale))
        s = read_scribble_folder(tmp_path, size=size)
        assert s.size == size
        # Max-pooling: each view pixel is a stroke iff a full-size stroke pixel falls in its footprint.
        rows, cols = (np.arange(n) * f // n for n, f in zip(size, full, strict=True))
        want = np.logical_or.reduceat(np.logical_or.reduceat(pos > 0, rows, axis=0), cols, axis=1)
        assert np.array_equal(s.positive, want)
        assert s.positive[550 * size[0] // 600, 20 * size[1] // 800], "the single dab survives"
        assert s.positive[:, 300 * size[1] // 800].sum() >= round(300 * scale) - 1, "the thin line stays a line"
        assert s.negative.any() and not (s.positive & s.negative).any()


def test_strokes_on_a_smaller_image_grow_by_nearest_neighbour():
    small = np.zeros((6, 8), bool)
    small[2, 3] = small[5, 0] = True
    assert np.array_equal(fit_to_size(small, (12, 16)), np.kron(small, np.ones((2, 2), bool)))
    assert fit_to_size(small, (6, 8)) is not None and np.array_equal(fit_to_size(small, (6, 8)), small)
    assert fit_to_size(small, (7, 9)).shape == (7, 9)  # 6x8 at 1.15 rounds to 7x9: the same aspect


def test_another_aspect_ratio_is_a_clear_error(tmp_path):
    stroke = np.zeros((600, 800), np.uint8)
    stroke[300, 400] = 255
    cv2.imwrite(str(tmp_path / "pos_wide.png"), stroke)
    cv2.imwrite(str(tmp_path / "neg_0.png"), stroke[::-1].copy())
    with pytest.raises(ValueError, match=r"pos_wide.png is 600x800 \(HxW\) but the view is 300x300, and not the same "
                                         r"aspect ratio"):
        read_scribble_folder(tmp_path, size=(300, 300))
    with pytest.raises(ValueError, match="not the same aspect ratio"):
        fit_to_size(stroke > 0, (152, 200))  # 600x800 at 0.25 is 150x200; two rows off is not rounding
    assert fit_to_size(stroke > 0, (151, 200)).shape == (151, 200)  # one row off is


def test_a_loop_around_the_object_fences_off_everything_outside_it():
    h, w = 50, 60
    loop = np.zeros((h, w), np.uint8)
    cv2.circle(loop, (30, 25), 15, 1, 2)
    positive = np.zeros((h, w), bool)
    positive[25, 30] = True
    yy, xx = np.mgrid[:h, :w]
    outside = (yy - 25) ** 2 + (xx - 30) ** 2 > 17**2
    strokes = Scribbles(positive, loop > 0)
    fenced = strokes.fenced_off()
    assert fenced[outside].all() and not fenced[(yy - 25) ** 2 + (xx - 30) ** 2 < 13**2].any()
    sampled = strokes.with_fenced_background(100, seed=0)
    added = sampled.negative & ~strokes.negative
    assert added.sum() == 100 and fenced[added].all() and not (sampled.negative & sampled.positive).any()
    assert (strokes.with_fenced_background(100, seed=0).negative == sampled.negative).all()  # seeded
    # An open stroke beside the object fences nothing off; with the foreground stroke outside the loop, its inside is.
    open_stroke = np.zeros((h, w), bool)
    open_stroke[5:45, 50] = True
    assert not Scribbles(positive, open_stroke).fenced_off().any()
    inside = Scribbles(outside & (yy == 2) & (xx == 3), loop > 0).fenced_off()
    assert inside[25, 30] and not inside[outside].any()
