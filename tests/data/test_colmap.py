"""COLMAP models read against pycolmap's own projections; SfM end to end on synthetic images."""

import numpy as np
import pycolmap
import pytest

from jaxell.data.colmap import load_cameras, run_sfm


def synthetic(n_frames=4, model="PINHOLE", params=(1280.0, 1200.0, 512.0, 384.0), points=60):
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs = 1
    o.num_cameras_per_rig = 1
    o.num_frames_per_rig = n_frames
    o.num_points3D = points
    o.camera_model_id = getattr(pycolmap.CameraModelId, model)
    o.camera_params = list(params)
    return pycolmap.synthesize_dataset(o)


@pytest.mark.parametrize("text", [False, True])
def test_cameras_agree_with_pycolmap_projections(tmp_path, text):
    rec = synthetic()
    (rec.write_text if text else rec.write)(tmp_path)
    images = load_cameras(tmp_path, image_dir=tmp_path / "images")
    assert len(images) == 4 and [im.name for im in images] == sorted(im.name for im in images)
    by_name = {im.name: im for im in rec.images.values()}
    pts = np.array([p.xyz for p in rec.points3D.values()])
    for im in images:
        ref = by_name[im.name]
        assert (im.width, im.height) == (1024, 768)
        assert im.path == tmp_path / "images" / im.name
        np.testing.assert_allclose(im.center, ref.projection_center(), atol=1e-9)
        x = (pts @ im.R.T + im.t) @ im.K.T
        uv = x[:, :2] / x[:, 2:]
        colmap_uv = np.array([ref.project_point(p) for p in pts])
        # COLMAP's pixel origin is the corner of the top-left pixel, jaxell's its centre.
        np.testing.assert_allclose(uv, colmap_uv - 0.5, atol=1e-7)
    np.testing.assert_allclose(images[0].K, [[1280, 0, 511.5], [0, 1200, 383.5], [0, 0, 1]])


def test_distorted_models_need_consent(tmp_path):
    synthetic(3, "SIMPLE_RADIAL", (1000.0, 512.0, 384.0, 0.05)).write(tmp_path)
    with pytest.raises(ValueError, match="distorted model SIMPLE_RADIAL"):
        load_cameras(tmp_path)
    images = load_cameras(tmp_path, ignore_distortion=True)
    np.testing.assert_allclose(images[0].K, [[1000, 0, 511.5], [0, 1000, 383.5], [0, 0, 1]])


def test_missing_and_corrupted_models(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere"):
        load_cameras(tmp_path / "nothere")
    with pytest.raises(FileNotFoundError, match="not a COLMAP model"):
        load_cameras(tmp_path)
    synthetic(3).write(tmp_path)
    data = (tmp_path / "images.bin").read_bytes()
    (tmp_path / "images.bin").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"images\.bin: image \d+ 2D points: .* \(truncated\?\)"):
        load_cameras(tmp_path)


def test_sfm_end_to_end_registers_the_images(tmp_path):
    """Six 1024×768 images synthesised by pycolmap (SfM fails at 640×480)."""
    rec = synthetic(6, points=300)
    image_dir = tmp_path / "images"
    image_dir.mkdir()
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, image_dir)
    model = run_sfm(image_dir, tmp_path / "sfm")
    images = load_cameras(model)
    assert len(images) >= 0.9 * 6
    # Recovered camera centres match the truth up to a similarity (Umeyama).
    truth = {im.name: im.projection_center() for im in rec.images.values()}
    A = np.array([im.center for im in images])
    B = np.array([truth[im.name] for im in images])
    a, b = A - A.mean(0), B - B.mean(0)
    U, S, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    Rs = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.sum(a * a)
    err = np.linalg.norm(s * a @ Rs.T - b, axis=1)
    print(f"SfM: {len(images)}/6 registered, centre error after similarity {err.max():.2e}")
    assert err.max() < 1e-2 * np.linalg.norm(b, axis=1).max()
