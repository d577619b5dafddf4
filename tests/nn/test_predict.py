"""Test-time augmentation: the views are mapped back to the image exactly.

The network here is a stand-in that reads the ellipse off its crop by image moments (a filled
ellipse's centroid is its centre and its second moments are Σ / 4), so any error in the views'
homographies, their inverses or the averaging shows up as a pixel error against the truth the
image was drawn from.
"""

import dataclasses

import cv2
import numpy as np
import pytest

from jaxell.geometry import Ellipse
from jaxell.nn.predict import predict_each, predict_ellipses, tta_homographies


@dataclasses.dataclass(frozen=True)
class _Config:
    input_size: int


class MomentNetwork:
    """Crop-normalised ellipses of the bright blob in each crop, from its image moments."""

    def __init__(self, size: int):
        self.config = _Config(size)

    def __call__(self, crops):
        s = self.config.input_size
        out = []
        for c in crops:
            w = c[..., 0].astype(np.float64) / 255.0
            y, x = np.mgrid[0:s, 0:s].astype(np.float64)
            m = w.sum()
            cx, cy = (w * x).sum() / m, (w * y).sum() / m
            cov = (
                np.array(
                    [
                        [(w * (x - cx) ** 2).sum(), (w * (x - cx) * (y - cy)).sum()],
                        [(w * (x - cx) * (y - cy)).sum(), (w * (y - cy) ** 2).sum()],
                    ]
                )
                / m
            )
            vals, vecs = np.linalg.eigh(4 * cov)
            angle = np.arctan2(vecs[1, 1], vecs[0, 1])
            out.append(((cx + 0.5) / s, (cy + 0.5) / s, *np.sqrt(vals[::-1]) / s, angle))
        o = np.asarray(out)
        return Ellipse(o[:, :2], o[:, 2:4], o[:, 4])


def _scene(center, axes, angle_deg):
    """A 240×320 image holding one filled ellipse, antialiased by 8× supersampling."""
    k = 8
    big = np.zeros((240 * k, 320 * k), np.uint8)
    c = tuple(int(round((v + 0.5) * k - 0.5)) for v in center)
    cv2.ellipse(big, c, tuple(int(round(a * k)) for a in axes), angle_deg, 0, 360, 255, -1)
    small = cv2.resize(big, (320, 240), interpolation=cv2.INTER_AREA)
    return np.repeat(small[..., None], 3, axis=-1)


@pytest.mark.parametrize("tta", [1, 2, 4, 9])
def test_tta_views_are_mapped_back_to_the_drawn_ellipse(tta):
    center, axes, angle = (150.3, 118.6), (52.0, 27.0), 25.0
    image = _scene(center, axes, angle)
    box = np.array([[80.0, 70.0, 215.0, 170.0]])  # a loose box around it
    e = predict_ellipses(image, box, [MomentNetwork(96)], tta=tta)
    assert e.shape == (1, 1)
    np.testing.assert_allclose(e.center[0, 0], center, atol=0.35)
    np.testing.assert_allclose(e.axes[0, 0], axes, atol=0.6)
    assert abs((np.degrees(e.angle[0, 0]) - angle + 90) % 180 - 90) < 1.0


def test_tta_homographies_start_with_the_identity_and_are_distinct():
    H = tta_homographies(64, 9)
    assert H.shape == (9, 3, 3)
    np.testing.assert_array_equal(H[0], np.eye(3))
    flat = H.reshape(9, -1)
    assert len({tuple(np.round(r, 9)) for r in flat}) == 9
    # Rotations keep the crop centre fixed.
    c = np.array([31.5, 31.5, 1.0])
    np.testing.assert_allclose(H[1] @ c, c, atol=1e-9)
    for bad in (0, 10, 2.5):
        with pytest.raises(ValueError, match="tta"):
            tta_homographies(64, bad)


def test_tta_mean_keeps_the_geometric_mean_area_of_differently_oriented_views():
    # Four views of one ellipse whose angle disagrees by up to ±30°: the mean shape matrix is
    # rounder and larger (Minkowski); the average keeps the views' area, π·40·10, the mean
    # centre, and the orientation the views agree on (0°).
    from jaxell.nn.predict import _mean_ellipse

    ang = np.radians([-30.0, -10.0, 10.0, 30.0])
    views = Ellipse(np.array([[10.0, 20.0], [12.0, 20.0], [10.0, 22.0], [12.0, 22.0]]),
                    np.tile([40.0, 10.0], (4, 1)), ang)  # fmt: skip
    m = _mean_ellipse(views, axis=0)
    np.testing.assert_allclose(m.center, [11.0, 21.0])
    np.testing.assert_allclose(np.prod(m.axes), 400.0, rtol=1e-12)
    assert abs(float(m.angle)) < 1e-9
    # Its aspect is that of the mean shape matrix: [[a²c̄² + b²s̄², ·], [·, a²s̄² + b²c̄²]],
    # c̄² = mean cos², s̄² = mean sin² (the off-diagonal term cancels by symmetry).
    c2 = np.mean(np.cos(ang) ** 2)
    big, small = 1600 * c2 + 100 * (1 - c2), 1600 * (1 - c2) + 100 * c2
    np.testing.assert_allclose(m.axes[0] / m.axes[1], np.sqrt(big / small), rtol=1e-12)
    assert np.sqrt(big * small) > 400.0  # what the mean shape matrix alone would give
    # Views of different sizes and one orientation: the geometric mean of the areas.
    sized = Ellipse(np.zeros((2, 2)), np.array([[20.0, 10.0], [80.0, 40.0]]), np.zeros(2))
    np.testing.assert_allclose(_mean_ellipse(sized, axis=0).axes, [40.0, 20.0], rtol=1e-12)


@pytest.mark.parametrize("tta", [1, 9])
def test_predict_each_is_predict_ellipses_image_by_image(tta):
    scenes = [((150.3, 118.6), (52.0, 27.0), 25.0), ((160.0, 120.0), (40.0, 30.0), -60.0),
              ((140.5, 110.2), (60.0, 22.0), 80.0)]  # fmt: skip
    images = [_scene(*s) for s in scenes]
    boxes = np.array([[80.0, 70.0, 215.0, 170.0], [110.0, 80.0, 210.0, 160.0],
                      [70.0, 50.0, 215.0, 170.0]])  # fmt: skip
    net = MomentNetwork(96)
    got = predict_each(images, boxes, net, tta=tta)
    assert got.shape == (3,)
    for i in range(3):
        one = predict_ellipses(images[i], boxes[i : i + 1], [net], tta=tta)
        for a, b in zip((got.center, got.axes, got.angle), (one.center, one.axes, one.angle),
                        strict=True):  # fmt: skip
            np.testing.assert_allclose(a[i], b[0, 0], rtol=1e-12, atol=1e-9)
    with pytest.raises(ValueError, match="pair up"):
        predict_each(images[:2], boxes, net)


def test_network_outputs_in_chunks_equal_one_call(monkeypatch):
    from flax import nnx

    from jaxell.nn import predict as P
    from jaxell.nn.model import EllipseRegressor
    from tests.nn._toy import TINY

    model = EllipseRegressor(TINY, seed=3)
    model.eval()
    _, params, stats = nnx.split(model, nnx.Param, ...)
    net = P.Network(TINY, params, stats)
    crops = np.random.default_rng(0).integers(0, 256, (11, 32, 32, 3), dtype=np.uint8)
    whole = net.outputs(crops)  # one call of 16 (11 padded)
    monkeypatch.setattr(P, "_CHUNK_BYTES", 4 * 32 * 32 * 3)  # chunks of 4: 4 + 4 + 3 (padded)
    chunked = net.outputs(crops)
    assert chunked.shape == whole.shape == (11, TINY.outputs)
    np.testing.assert_allclose(chunked, whole, rtol=1e-5, atol=1e-6)
    assert net.outputs(crops[:0]).shape == (0, TINY.outputs)
