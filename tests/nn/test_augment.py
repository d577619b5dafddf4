import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxell.geometry import Ellipse, transform_ellipse
from jaxell.nn.augment import (
    NO_AUGMENT,
    AugmentConfig,
    Backgrounds,
    EllipseData,
    batch_crops,
    batch_homographies,
    batch_labels,
    ellipse_mask,
    make_batch,
    photometric,
)
from jaxell.nn.crops import (
    crop_homography,
    crop_images,
    from_crop,
    normalise_homography,
    square_boxes,
    to_crop,
)
from tests.nn._toy import toy

#: Geometric augmentations always on, photometric ones reduced to the identity.
GEOMETRIC = AugmentConfig(p=1.0, jitter=(0.0, 0.0, 0.0, 0.0), blur_sigma=(1e-3, 1e-3))
#: Stronger than the reference's magnitudes, to exercise the label transform.
STRONG = AugmentConfig(p=1.0, perspective_px=25, rotation_deg=45, shift_px=40)
#: Scaling alone (``zoom``), strong.
ZOOM = AugmentConfig(p=1.0, perspective_px=0, rotation_deg=0, shift_px=0, zoom=0.3,
                     jitter=(0.0, 0.0, 0.0, 0.0), blur_sigma=(1e-3, 1e-3))  # fmt: skip


def test_square_boxes_and_crop_coordinates():
    q = square_boxes([[10, 20, 50, 30]])
    np.testing.assert_allclose(q, [[10, 5, 50, 45]])
    with pytest.raises(ValueError, match="x1 > x0"):
        square_boxes([[10, 20, 5, 30]])
    # A linear ramp image samples exactly: crop pixel u sits at x0 + (u + ½) s / size.
    H, W = 120, 160
    y, x = np.mgrid[0:H, 0:W]
    img = np.stack([x, y, np.zeros_like(x)], -1).astype(np.uint8)
    box = np.array([40.0, 30.0, 104.0, 94.0])  # 64 px square, scaled by 1/2 into 32 px
    crop = crop_images(img, box[None], 32)[0].astype(np.float64)
    u = np.arange(32)
    np.testing.assert_allclose(crop[0, :, 0], 40 + (u + 0.5) * 2, atol=1)
    np.testing.assert_allclose(crop[:, 0, 1], 30 + (u + 0.5) * 2, atol=1)
    # Outside the image: the constant.
    assert np.all(crop_images(img, [[-200.0, -200.0, -150.0, -150.0]], 8) == 0)


def test_label_normalisation_round_trip_and_agreement_with_the_homography(rng):
    n = 20
    boxes = np.c_[rng.uniform(0, 300, (n, 2)), np.zeros((n, 2))]
    boxes[:, 2:] = boxes[:, :2] + rng.uniform(10, 200, (n, 2))
    e = Ellipse(
        boxes[:, :2] + rng.uniform(0, 50, (n, 2)),
        rng.uniform(3, 90, (n, 2)),
        rng.uniform(-np.pi / 2, np.pi / 2, n),
    )
    c = to_crop(e, boxes)
    back = from_crop(c, boxes)
    for f in ("center", "axes", "angle"):
        np.testing.assert_allclose(getattr(back, f), getattr(e, f), rtol=1e-12, atol=1e-9)
    # The closed form equals the exact conic transform through N · M (crop pixels of any size).
    NM = normalise_homography(48) @ crop_homography(square_boxes(boxes), 48)
    t, ok = transform_ellipse(Ellipse.create(e.center, e.axes, e.angle), jnp.asarray(NM))
    assert np.all(np.asarray(ok))
    np.testing.assert_allclose(np.asarray(t.center), c.center, atol=1e-9)
    np.testing.assert_allclose(np.sort(np.asarray(t.axes), 1), np.sort(c.axes, 1), rtol=1e-9)


def _mask_iou(a, b):
    return (a & b).sum() / (a | b).sum()


@pytest.mark.parametrize("cfg", [GEOMETRIC, STRONG, ZOOM], ids=["reference", "strong", "zoom"])
def test_warped_label_mask_matches_the_transformed_label(cfg, rng):
    """Image and label go through the same homography: IoU of masks ≥ 0.98."""
    # Large frames: the test is of the geometry, not of the staircase of a small raster.
    data = toy(6, seed=11, frame=384)
    # The "image" is the label ellipse drawn filled (pixel centres inside), white on black.
    # (Not cv2.ellipse: it fills every pixel the outline touches, half a pixel too wide.)
    frames = []
    for i in range(len(data)):
        m = ellipse_mask(data.ellipses[i], data.images[i].shape[:2])
        frames.append(np.repeat(m[..., None], 3, -1).astype(np.uint8) * 255)
    masks = EllipseData(np.stack(frames), data.boxes, data.ellipses)
    size = 128
    for seed in range(3):
        imgs, lab, H, valid = make_batch(
            masks, np.arange(len(data)), size, np.random.default_rng(seed), cfg
        )
        assert np.all(valid)
        assert not np.allclose(H, crop_homography(square_boxes(data.boxes), size))
        for k in range(len(data)):
            warped = imgs[k, ..., 0] >= 128
            px = Ellipse(lab.center[k] * size - 0.5, lab.axes[k] * size, lab.angle[k])
            iou = _mask_iou(warped, ellipse_mask(px, size))
            assert iou >= 0.98, (seed, k, iou)


def test_zoom_scales_the_label_about_the_crop_centre():
    """``zoom`` alone: each label is the unaugmented one scaled about the crop centre by one
    factor in [1/1.3, 1.3] (both semi-axes and the centre's offset alike), the factors differ."""
    data = toy(8, seed=5)
    idx = np.arange(len(data))
    _, plain, _, _ = make_batch(data, idx, 64, np.random.default_rng(0), NO_AUGMENT)
    _, zoomed, _, _ = make_batch(data, idx, 64, np.random.default_rng(0), ZOOM)
    k = np.asarray(zoomed.axes, np.float64) / np.asarray(plain.axes, np.float64)  # float32 labels
    np.testing.assert_allclose(k[:, 0], k[:, 1], rtol=1e-5)
    assert np.all((k >= 1 / 1.3 - 1e-5) & (k <= 1.3 + 1e-5)) and np.ptp(k) > 0.05
    c0 = 0.5  # the crop centre, pixel (S − 1) / 2, crop-normalised ((x + ½) / S)
    off = np.asarray(zoomed.center, np.float64) - c0
    np.testing.assert_allclose(off, k * (np.asarray(plain.center, np.float64) - c0), atol=1e-6)
    np.testing.assert_allclose(np.asarray(zoomed.angle), np.asarray(plain.angle), atol=1e-5)
    with pytest.raises(ValueError, match="zoom"):
        AugmentConfig(zoom=-0.1)


def test_batches_are_deterministic_for_a_seed():
    data = toy(4, seed=2)
    a = make_batch(data, [3, 1], 32, np.random.default_rng(9), AugmentConfig(), "ellipse")
    b = make_batch(data, [3, 1], 32, np.random.default_rng(9), AugmentConfig(), "ellipse")
    c = make_batch(data, [3, 1], 32, np.random.default_rng(10), AugmentConfig(), "ellipse")
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


def test_an_epochs_labels_in_one_call_give_the_batches_of_make_batch():
    # What train() does: each batch's homographies drawn first, the epoch's labels transformed
    # in one call, then each batch's crops from its own generator, where make_batch left it.
    data = toy(6, seed=3)
    batches, seeds = [[4, 0], [2, 5], [1, 3]], [7, 8, 9]
    want = [
        make_batch(data, b, 32, np.random.default_rng(s), STRONG, "ellipse")
        for b, s in zip(batches, seeds, strict=True)
    ]
    rngs = [np.random.default_rng(s) for s in seeds]
    H = [batch_homographies(data, b, 32, r, STRONG) for b, r in zip(batches, rngs, strict=True)]
    lab, valid = batch_labels(data, np.concatenate(batches), np.concatenate(H), 32)
    for k, (b, r) in enumerate(zip(batches, rngs, strict=True)):
        rows = slice(2 * k, 2 * k + 2)
        lb = Ellipse(lab.center[rows], lab.axes[rows], lab.angle[rows])
        imgs = batch_crops(data, b, H[k], lb, valid[rows], 32, r, STRONG, "ellipse")
        w_imgs, w_lab, w_H, w_valid = want[k]
        np.testing.assert_array_equal(H[k], w_H)
        np.testing.assert_array_equal(valid[rows], w_valid)
        for got, exp in zip(jax.tree.leaves(lb), jax.tree.leaves(w_lab), strict=True):
            np.testing.assert_allclose(got, exp, rtol=0, atol=1e-6)
        assert np.abs(imgs.astype(int) - w_imgs).max() <= 1  # the ellipse mask's rounding
        assert not np.array_equal(imgs, want[(k + 1) % 3][0])


@pytest.mark.parametrize("masking", ["ellipse", "mask"])
def test_masking_replaces_only_the_outside(masking):
    data = toy(3, seed=4)
    size = 64
    plain, lab, H, _ = make_batch(data, [0, 1, 2], size, np.random.default_rng(1), NO_AUGMENT)
    masked, lab2, _, _ = make_batch(
        data, [0, 1, 2], size, np.random.default_rng(1), NO_AUGMENT, masking
    )
    np.testing.assert_allclose(lab2.center, lab.center)
    for k in range(3):
        if masking == "ellipse":
            px = Ellipse(lab.center[k] * size - 0.5, lab.axes[k] * size, lab.angle[k])
            inside = ellipse_mask(px, size)
        else:
            inside = cv2.warpPerspective(
                data.masks[k].astype(np.uint8), H[k], (size, size), flags=cv2.INTER_NEAREST
            ).astype(bool)
            inside = cv2.erode(inside.astype(np.uint8), np.ones((3, 3))).astype(bool)
        same = np.all(masked[k] == plain[k], axis=-1)
        assert same[inside].mean() > 0.99
        assert same[~inside].mean() < 0.2
    with pytest.raises(ValueError, match="masks"):
        make_batch(
            EllipseData(data.images, data.boxes, data.ellipses),
            [0],
            32,
            np.random.default_rng(0),
            NO_AUGMENT,
            "mask",
        )


def test_photometric_changes_colours_not_geometry(rng, tmp_path):
    crop = toy(1, seed=6).images[0][:64, :64]
    assert np.array_equal(photometric(crop, rng, NO_AUGMENT), crop)
    out = photometric(crop, np.random.default_rng(0), AugmentConfig(p=1.0))
    assert out.shape == crop.shape and out.dtype == np.uint8
    assert not np.array_equal(out, crop)
    # Brightness alone scales the pixel values by one factor.
    only_b = AugmentConfig(p=1.0, jitter=(0.5, 0.0, 0.0, 0.0), blur_sigma=(1e-3, 1e-3))
    b = photometric(crop, np.random.default_rng(3), only_b).astype(np.float64)
    ratio = b[crop > 40] / crop[crop > 40]
    assert ratio.std() < 0.02 and abs(ratio.mean() - 1) > 0.01
    # Folder backgrounds: random crops of the images found there.
    cv2.imwrite(str(tmp_path / "bg.png"), np.full((50, 70, 3), (10, 20, 200), np.uint8))
    bg = Backgrounds(tmp_path).sample(rng, 16)
    assert bg.shape == (16, 16, 3) and np.all(bg == (200, 20, 10))  # BGR file, RGB out
    with pytest.raises(ValueError, match="no images"):
        Backgrounds(tmp_path / "nothing")


def test_data_round_trip_through_npz(tmp_path):
    data = toy(3, seed=8)
    back = EllipseData.load(data.save(tmp_path / "d.npz"))
    np.testing.assert_array_equal(back.images, data.images)
    np.testing.assert_array_equal(back.masks, data.masks)
    np.testing.assert_allclose(back.ellipses.center, data.ellipses.center)
    ragged = EllipseData([data.images[0], data.images[1][:80]], data.boxes[:2], data.ellipses[:2])
    back = EllipseData.load(ragged.save(tmp_path / "r.npz"))
    assert back.images[1].shape == (80, 96, 3) and back.masks is None
    with pytest.raises(ValueError, match="boxes"):
        EllipseData(data.images, data.boxes[:2], data.ellipses)
