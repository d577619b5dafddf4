"""Training data for the regressor: the data interface, augmentation and masking.

``EllipseData`` is what the experiments feed in (frames, boxes, ellipse labels in image
pixels, optional object masks). ``make_batch`` turns a set of its indices into network inputs
and crop-normalised labels:

1. A random augmentation homography ``A`` (crop pixels → crop pixels): perspective corner
   jitter, in-plane rotation about the crop centre and shift, each with probability ``p``
   (paper, "Data augmentation"; magnitudes of the reference, given for a 256-pixel crop and
   scaled to the crop size).
2. One warp of the *original frame* through ``H = A · M_crop`` (bicubic): content rotated or
   shifted into the crop is real image content, and the image is interpolated once.
3. The label follows exactly: ``transform_ellipse(ellipse, N · H)`` with ``N`` the
   crop-pixel → crop-normalised map (a conic maps to a conic).
4. Masking for the background study: ``"none"``, ``"ellipse"`` (outside the transformed label
   ellipse replaced by a random background) or ``"mask"`` (outside the object mask, warped by
   the same ``H``, replaced).
5. Photometric changes, each with probability ``p``: colour jitter (brightness, contrast,
   saturation, hue) and a Gaussian blur of random size.

Everything is drawn from one ``numpy.random.Generator``: a batch is a pure function of the
data, the indices and the seed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxell.geometry import Ellipse, transform_ellipse
from jaxell.nn.crops import crop_homography, normalise_homography, square_boxes, warp

__all__ = [
    "EllipseData",
    "AugmentConfig",
    "NO_AUGMENT",
    "MASKINGS",
    "Backgrounds",
    "sample_homography",
    "photometric",
    "ellipse_mask",
    "make_batch",
    "batch_homographies",
    "batch_labels",
    "batch_crops",
]

MASKINGS = ("none", "ellipse", "mask")


@dataclasses.dataclass
class EllipseData:
    """Training or validation data for one object's network, in memory.

    **Fields:**
    - `images`: ``(N, H, W, 3)`` uint8 array, or a sequence of N ``(Hᵢ, Wᵢ, 3)`` uint8 frames
      (RGB or BGR, as long as training and prediction agree).
    - `boxes`: ``(N, 4)`` detection boxes of the object, xyxy pixels.
    - `ellipses`: ``Ellipse`` of batch shape ``(N,)``, the object's label (the projection of its
      ellipsoid), image pixels.
    - `masks`: optional ``(N, H, W)`` bool array or sequence of ``(Hᵢ, Wᵢ)`` masks of the
      object, for the ``"mask"`` masking strategy.
    - `objects`: optional ``(N,)`` int, the head of a shared network (``ModelConfig.objects``)
      each sample belongs to; None: all 0 (one network per object).
    """

    images: np.ndarray | Sequence[np.ndarray]
    boxes: np.ndarray
    ellipses: Ellipse
    masks: np.ndarray | Sequence[np.ndarray] | None = None
    objects: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.images)
        self.boxes = np.asarray(self.boxes, np.float64)
        if self.boxes.shape != (n, 4):
            raise ValueError(f"boxes must have shape ({n}, 4), got {self.boxes.shape}")
        square_boxes(self.boxes)  # validates
        e = self.ellipses
        self.ellipses = Ellipse(
            np.asarray(e.center, np.float64),
            np.asarray(e.axes, np.float64),
            np.asarray(e.angle, np.float64),
        )
        if self.ellipses.angle.shape != (n,):
            raise ValueError(f"ellipses must have batch shape ({n},), got {self.ellipses.shape}")
        if self.objects is not None:
            obj = np.asarray(self.objects)
            if obj.shape != (n,) or not np.issubdtype(obj.dtype, np.integer) or np.any(obj < 0):
                raise ValueError(f"objects must be ({n},) integers >= 0, got {self.objects!r}")
            self.objects = obj.astype(np.int32)
        if self.masks is not None and len(self.masks) != n:
            raise ValueError(f"masks must hold {n} masks, got {len(self.masks)}")
        for i in (0, n - 1) if n else ():
            im = self.images[i]
            if im.dtype != np.uint8 or im.ndim != 3 or im.shape[-1] != 3:
                raise ValueError(f"images[{i}] must be (H, W, 3) uint8, got {im.shape} {im.dtype}")

    def __len__(self) -> int:
        return len(self.images)

    def object_ids(self, idx=None) -> np.ndarray:
        """The head index ``(len(idx),)`` int32 of the samples ``idx`` (default all)."""
        idx = np.arange(len(self)) if idx is None else np.asarray(idx)
        if self.objects is None:
            return np.zeros(len(idx), np.int32)
        return self.objects[idx]

    @staticmethod
    def concatenate(parts: Sequence[EllipseData]) -> EllipseData:
        """One dataset of several objects' data, sample ``i`` of ``parts[k]`` with head ``k``."""
        images, masks = [], []
        for d in parts:
            images.extend(list(d.images))
            masks.extend(list(d.masks) if d.masks is not None else [])
        return EllipseData(
            images,
            np.concatenate([d.boxes for d in parts]),
            Ellipse(
                *(
                    np.concatenate([getattr(d.ellipses, f) for d in parts])
                    for f in ("center", "axes", "angle")
                )
            ),  # fmt: skip
            masks if all(d.masks is not None for d in parts) else None,
            np.concatenate([np.full(len(d), k, np.int32) for k, d in enumerate(parts)]),
        )

    def save(self, path: str | Path) -> Path:
        """Write to an ``.npz`` (frames of different sizes are stored one array each)."""
        arrays = {
            "boxes": self.boxes,
            "center": self.ellipses.center,
            "axes": self.ellipses.axes,
            "angle": self.ellipses.angle,
        }
        if self.objects is not None:
            arrays["objects"] = self.objects
        for name, seq in (("images", self.images), ("masks", self.masks)):
            if seq is None:
                continue
            if len({np.shape(x) for x in seq}) <= 1:
                arrays[name] = np.asarray(seq)
            else:
                arrays.update({f"{name}_{i:06d}": np.asarray(x) for i, x in enumerate(seq)})
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **arrays)
        return path

    @staticmethod
    def load(path: str | Path) -> EllipseData:
        with np.load(path) as z:
            keys = set(z.files)

            def seq(name):
                if name in keys:
                    return z[name]
                parts = sorted(k for k in keys if k.startswith(name + "_"))
                return [z[k] for k in parts] if parts else None

            return EllipseData(
                seq("images"),
                z["boxes"],
                Ellipse(z["center"], z["axes"], z["angle"]),
                seq("masks"),
                z["objects"] if "objects" in keys else None,
            )

    def subset(self, idx) -> EllipseData:
        idx = np.asarray(idx)
        pick = lambda seq: seq[idx] if isinstance(seq, np.ndarray) else [seq[i] for i in idx]
        return EllipseData(
            pick(self.images),
            self.boxes[idx],
            self.ellipses[idx],
            None if self.masks is None else pick(self.masks),
            None if self.objects is None else self.objects[idx],
        )


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Augmentation magnitudes, in pixels of a ``reference_size`` crop (the reference's 256).

    **Fields:**
    - `p`: probability of each augmentation (0 disables all).
    - `perspective_px`: corner jitter of the perspective homography, ± pixels.
    - `rotation_deg`: in-plane rotation about the crop centre, ± degrees.
    - `shift_px`: translation, ± pixels per axis.
    - `zoom`: scaling about the crop centre by a factor log-uniform in [1/(1 + z), 1 + z]
      (0: none, the reference; the default draws nothing, so runs without it are unchanged).
    - `blur_sigma`: range of the Gaussian blur's σ, pixels.
    - `jitter`: colour-jitter strengths (brightness, contrast, saturation, hue), torchvision's
      meaning: factors in [1 − s, 1 + s], hue shift in ± s of a turn.
    """

    p: float = 0.5
    perspective_px: float = 5.0
    rotation_deg: float = 30.0
    shift_px: float = 20.0
    zoom: float = 0.0
    blur_sigma: tuple[float, float] = (0.5, 1.5)
    jitter: tuple[float, float, float, float] = (0.1, 0.1, 0.1, 0.05)
    reference_size: int = 256

    def __post_init__(self):
        z = self.zoom
        if isinstance(z, bool) or not (isinstance(z, int | float) and 0 <= z < 1e300):
            raise ValueError(f"AugmentConfig.zoom must be a finite number >= 0, got {z!r}")


NO_AUGMENT = AugmentConfig(p=0.0)


def sample_homography(rng: np.random.Generator, size: int, cfg: AugmentConfig) -> np.ndarray:
    """Random augmentation homography ``A (3, 3)`` acting on crop pixels of a ``size`` crop."""
    scale = size / cfg.reference_size
    A = np.eye(3)
    c = (size - 1) / 2
    if rng.random() < cfg.p:
        src = np.array([[0, 0], [size - 1, 0], [size - 1, size - 1], [0, size - 1]], np.float32)
        jit = rng.uniform(-1, 1, (4, 2)) * cfg.perspective_px * scale
        P = cv2.getPerspectiveTransform(src, (src + jit).astype(np.float32))
        A = P @ A
    if rng.random() < cfg.p:
        t = math.radians(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg))
        ct, st = math.cos(t), math.sin(t)
        R = np.array([[ct, -st, c - ct * c + st * c], [st, ct, c - st * c - ct * c], [0, 0, 1]])
        A = R @ A
    if cfg.zoom > 0 and rng.random() < cfg.p:
        z = math.exp(rng.uniform(-1, 1) * math.log1p(cfg.zoom))
        A = np.array([[z, 0, c - z * c], [0, z, c - z * c], [0, 0, 1.0]]) @ A
    if rng.random() < cfg.p:
        d = rng.uniform(-1, 1, 2) * cfg.shift_px * scale
        A = np.array([[1, 0, d[0]], [0, 1, d[1]], [0, 0, 1.0]]) @ A
    return A


def photometric(crop: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Colour jitter and Gaussian blur of a uint8 crop ``(S, S, 3)``, each with probability p."""
    out = crop
    if rng.random() < cfg.p:
        b, c, s, h = cfg.jitter
        f = out.astype(np.float32)
        gray_w = np.array([0.299, 0.587, 0.114], np.float32)
        for op in rng.permutation(4):
            if op == 0:
                f = f * rng.uniform(1 - b, 1 + b)
            elif op == 1:
                m = float((f @ gray_w).mean())
                f = (f - m) * rng.uniform(1 - c, 1 + c) + m
            elif op == 2:
                g = (f @ gray_w)[..., None]
                f = (f - g) * rng.uniform(1 - s, 1 + s) + g
            else:
                shift = rng.uniform(-h, h)
                hsv = cv2.cvtColor(np.clip(f, 0, 255).astype(np.uint8), cv2.COLOR_RGB2HSV)
                hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + round(shift * 180)) % 180).astype(
                    np.uint8
                )
                f = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB).astype(np.float32)
        out = np.clip(f + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < cfg.p:
        scale = crop.shape[0] / cfg.reference_size
        sigma = rng.uniform(*cfg.blur_sigma) * max(scale, 0.25)
        k = 2 * max(1, math.ceil(3 * sigma)) + 1
        out = cv2.GaussianBlur(out, (k, k), sigma)
    return out


def ellipse_mask(ellipse_px: Ellipse, shape: int | tuple[int, int]) -> np.ndarray:
    """Pixels ``(H, W)`` (``shape``, or ``size`` for a square) whose centres lie inside one
    ellipse given in pixels."""
    h, w = (shape, shape) if np.ndim(shape) == 0 else shape
    c = np.asarray(ellipse_px.center, np.float64)
    a, b = np.asarray(ellipse_px.axes, np.float64)
    t = float(ellipse_px.angle)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    dx, dy = x - c[0], y - c[1]
    u = dx * math.cos(t) + dy * math.sin(t)
    v = -dx * math.sin(t) + dy * math.cos(t)
    return (u / a) ** 2 + (v / b) ** 2 <= 1.0


class Backgrounds:
    """Random square backgrounds: procedural textures, or crops of the images in a folder."""

    def __init__(self, folder: str | Path | None = None):
        self.files = []
        if folder is not None:
            folder = Path(folder)
            exts = {".jpg", ".jpeg", ".png", ".bmp"}
            self.files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in exts)
            if not self.files:
                raise ValueError(f"backgrounds: no images in {str(folder)!r}")

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        if self.files:
            im = cv2.imread(str(self.files[rng.integers(len(self.files))]), cv2.IMREAD_COLOR)
            if im is not None:
                im = cv2.cvtColor(im, cv2.COLOR_BGR2RGB)
                h, w = im.shape[:2]
                s = int(rng.integers(max(8, min(h, w) // 4), min(h, w) + 1))
                y, x = int(rng.integers(0, h - s + 1)), int(rng.integers(0, w - s + 1))
                return cv2.resize(im[y : y + s, x : x + s], (size, size), cv2.INTER_AREA)
        return procedural_texture(rng, size)


def procedural_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A random texture ``(size, size, 3)`` uint8: gratings, smooth noise and a few shapes."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    img = np.zeros((size, size, 3), np.float32)
    for _ in range(int(rng.integers(1, 4))):
        f = rng.uniform(1, 12)
        t = rng.uniform(0, np.pi)
        wave = np.sin(2 * np.pi * f * (x * np.cos(t) + y * np.sin(t)) + rng.uniform(0, 6.3))
        img += wave[..., None] * rng.uniform(-60, 60, 3).astype(np.float32)
    k = int(rng.integers(2, 9))
    noise = rng.uniform(-50, 50, (k, k, 3)).astype(np.float32)
    img += cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    img += rng.uniform(60, 190, 3).astype(np.float32)
    img = np.clip(img, 0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(0, 4))):
        color = tuple(int(v) for v in rng.integers(0, 256, 3))
        p = rng.integers(0, size, 4)
        if rng.random() < 0.5:
            cv2.rectangle(img, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), color, -1)
        else:
            r = int(rng.integers(2, max(3, size // 4)))
            cv2.circle(img, (int(p[0]), int(p[1])), r, color, -1)
    return img


_transform = jax.jit(transform_ellipse.kernel)


def batch_homographies(
    data: EllipseData, indices, size: int, rng: np.random.Generator, cfg: AugmentConfig
) -> np.ndarray:
    """Image → crop homographies ``(B, 3, 3)`` of ``data[indices]``: the square box crop, then a
    random augmentation drawn from ``rng`` (its first draws; ``batch_crops`` continues)."""
    M = crop_homography(square_boxes(data.boxes[np.asarray(indices)]), size)
    return np.stack([sample_homography(rng, size, cfg) @ M[i] for i in range(len(M))])


def batch_labels(data: EllipseData, indices, H: np.ndarray, size: int):
    """Crop-normalised labels ``Ellipse (B,)`` float32 and ``valid (B,)`` bool (NumPy) of
    ``data[indices]`` under homographies ``H (B, 3, 3)``, in one XLA call (any ``B``: a
    training run transforms an epoch's labels at once, so that its batches are made on the
    host alone)."""
    e = data.ellipses[np.asarray(indices)]
    # float32 is accurate here: transform_ellipse centres its factors (see the geometry docs).
    NH = jnp.asarray(normalise_homography(size) @ H, jnp.float32)
    lab, valid = _transform(Ellipse.create(e.center, e.axes, e.angle, dtype=jnp.float32), NH)
    return Ellipse(*(np.asarray(v) for v in (lab.center, lab.axes, lab.angle))), np.asarray(valid)


def batch_crops(
    data: EllipseData,
    indices,
    H: np.ndarray,
    labels: Ellipse,
    valid: np.ndarray,
    size: int,
    rng: np.random.Generator,
    cfg: AugmentConfig = NO_AUGMENT,
    masking: str = "none",
    backgrounds: Backgrounds | None = None,
) -> np.ndarray:
    """Crops ``(B, size, size, 3)`` uint8 of ``data[indices]`` warped by ``H`` (cv2, host only),
    masked (``labels``/``valid`` for ``masking="ellipse"``) and photometrically augmented with
    ``rng``."""
    if masking not in MASKINGS:
        raise ValueError(f"masking must be one of {MASKINGS}, got {masking!r}")
    if masking == "mask" and data.masks is None:
        raise ValueError("masking='mask' needs data.masks")
    idx = np.asarray(indices)
    bgs = backgrounds or Backgrounds()
    out = np.empty((len(idx), size, size, 3), np.uint8)
    for k, i in enumerate(idx):
        crop = warp(data.images[i], H[k], size, "cubic")
        if masking != "none":
            if masking == "ellipse":
                px = Ellipse(labels.center[k] * size - 0.5, labels.axes[k] * size, labels.angle[k])
                keep = ellipse_mask(px, size) if valid[k] else np.ones((size, size), bool)
            else:
                m = warp(data.masks[i].astype(np.uint8) * 255, H[k], size, "linear")
                keep = m >= 128
            crop = np.where(keep[..., None], crop, bgs.sample(rng, size))
        out[k] = photometric(crop, rng, cfg)
    return out


def make_batch(
    data: EllipseData,
    indices,
    size: int,
    rng: np.random.Generator,
    cfg: AugmentConfig = NO_AUGMENT,
    masking: str = "none",
    backgrounds: Backgrounds | None = None,
):
    """Crops, labels and homographies for ``data[indices]`` (``batch_homographies``,
    ``batch_labels``, ``batch_crops`` in turn).

    **Returns:** ``(images (B, size, size, 3) uint8, labels Ellipse (B,) float32
    crop-normalised, H (B, 3, 3) image → crop pixels, valid (B,) bool)``. ``valid`` is False
    where the warped label is not an ellipse (never for the default magnitudes); such slots
    should be left out of the loss.
    """
    H = batch_homographies(data, indices, size, rng, cfg)
    lab, valid = batch_labels(data, indices, H, size)
    out = batch_crops(data, indices, H, lab, valid, size, rng, cfg, masking, backgrounds)
    return out, lab, H, valid
