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
from jaxell.nn.predict import predict_ellipses, tta_homographies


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
