"""COLMAP models read against pycolmap's own projections; distorted models undistorted and
checked on the pixels of their images; SfM end to end on synthetic images."""

import cv2
import numpy as np
import pycolmap
import pytest

from jaxell.data.colmap import load_cameras, main, run_sfm, undistort_image, undistort_model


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


def distorted_model(root, model, params, spread=2.0):
    """A pycolmap synthetic reconstruction with a distorted camera, and its images.

    pycolmap's synthetic points fill only the central third of the image, where distortion is
    small; they are spread ``spread``× about their centroid and re-observed through the
    distorted camera (``img_from_cam``), so that they reach the image's outer part. Images are
    drawn by ``synthesize_images``: a textured disc per observation, a flat square of one
    random colour at its centre.
    """
    o = pycolmap.SyntheticDatasetOptions()
    o.num_frames_per_rig, o.num_points3D, o.num_points2D_without_point3D = 2, 40, 0
    o.camera_model_id = getattr(pycolmap.CameraModelId, model)
    o.camera_width, o.camera_height = 640, 480
    o.camera_params = list(params)
    pycolmap.set_random_seed(3)
    rec = pycolmap.synthesize_dataset(o)
    c = np.mean([p.xyz for p in rec.points3D.values()], axis=0)
    for p in rec.points3D.values():
        p.xyz = c + spread * (p.xyz - c)
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        for p in im.points2D:
            p.xy = cam.img_from_cam(im.cam_from_world() * rec.points3D[p.point3D_id].xyz)
    (root / "model").mkdir(parents=True)
    (root / "images").mkdir()
    rec.write(root / "model")
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, root / "images")
    return rec


def peak(image, x, colour, r=5):
    """Centroid (jaxell pixels) of the pixels of ``colour`` within ``r`` px of ``x``, or None."""
    c = np.round(x).astype(int)
    if not (r <= c[0] < image.shape[1] - r and r <= c[1] < image.shape[0] - r):
        return None
    w = image[c[1] - r : c[1] + r + 1, c[0] - r : c[0] + r + 1].astype(float)
    ys, xs = np.nonzero(np.linalg.norm(w - colour, axis=-1) < 30)
    return None if xs.size < 3 else np.array([xs.mean(), ys.mean()]) + c - r


@pytest.mark.parametrize(
    "model, params",
    [
        ("SIMPLE_RADIAL", (500.0, 320.0, 240.0, -0.1)),
        ("OPENCV", (500.0, 510.0, 322.0, 236.0, -0.12, 0.01, 0.001, -0.001)),
    ],
)
def test_undistorted_model_projects_onto_its_undistorted_images(tmp_path, model, params):
    """The truth is the synthetic scene: each 3D point's observation is a coloured square drawn
    in the distorted image. After `undistort_model`, jaxell's pinhole projection of the point
    must land on that square in the undistorted image (as close as the square's centroid is to
    the observation in the distorted image), and on the model's undistorted 2D points; the same
    model read with its distortion dropped misses the true observations by pixels.
    """
    rec = distorted_model(tmp_path, model, params)
    with pytest.raises(ValueError, match=f"distorted model {model}.*undistort_model"):
        load_cameras(tmp_path / "model")
    sparse = undistort_model(tmp_path / "model", tmp_path / "images", tmp_path / "und")
    assert sparse == tmp_path / "und" / "sparse"
    images = load_cameras(sparse)  # paths into the workspace's images, found by default
    dropped = {im.name: im for im in load_cameras(tmp_path / "model", ignore_distortion=True)}
    und = pycolmap.Reconstruction(sparse)
    by_name = {im.name: im for im in rec.images.values()}
    und_by_name = {im.name: im for im in und.images.values()}
    on_square, drawn, model_err, drop_err = [], [], [], []
    for im in images:
        assert im.path == tmp_path / "und" / "images" / im.name
        assert (im.width, im.height) != (640, 480)  # undistortion grows the image
        dist_img = cv2.imread(str(tmp_path / "images" / im.name))
        und_img = cv2.imread(str(im.path))
        for p, q in zip(by_name[im.name].points2D, und_by_name[im.name].points2D, strict=True):
            X = rec.points3D[p.point3D_id].xyz
            x = im.K @ (im.R @ X + im.t)
            x = x[:2] / x[2]
            model_err.append(np.linalg.norm(x - (q.xy - 0.5)))
            xd = p.xy - 0.5  # the true observation, jaxell pixels
            xo = dropped[im.name].K @ (dropped[im.name].R @ X + dropped[im.name].t)
            drop_err.append(np.linalg.norm(xo[:2] / xo[2] - xd))
            if not (0 <= xd[0] < 639 and 0 <= xd[1] < 479):
                continue
            colour = dist_img[int(round(xd[1])), int(round(xd[0]))].astype(float)
            a, b = peak(dist_img, xd, colour), peak(und_img, x, colour)
            if a is not None and b is not None:
                drawn.append(np.linalg.norm(a - xd))
                on_square.append(np.linalg.norm(b - x))
    on_square, drawn = np.array(on_square), np.array(drawn)
    print(
        f"{model}: {len(on_square)} squares; median offset undistorted "
        f"{np.median(on_square):.2f} px (drawn {np.median(drawn):.2f}), max {on_square.max():.2f};"
        f" distortion dropped: mean {np.mean(drop_err):.2f} px, max {np.max(drop_err):.2f}"
    )
    assert len(on_square) >= 100
    assert np.max(model_err) < 1e-6
    assert np.median(on_square) < np.median(drawn) + 0.25 and on_square.max() < 2.5
    assert np.mean(drop_err) > 1.5 and np.max(drop_err) > 4.0


def test_queries_are_undistorted_like_the_models_images(tmp_path):
    rec = distorted_model(tmp_path, "SIMPLE_RADIAL", (500.0, 320.0, 240.0, -0.1))
    sparse = undistort_model(tmp_path / "model", tmp_path / "images", tmp_path / "und")
    im = load_cameras(sparse)[0]
    camera_id = next(i.camera_id for i in rec.images.values() if i.name == im.name)
    query = cv2.imread(str(tmp_path / "images" / im.name))[..., ::-1]
    with pytest.raises(ValueError, match=r"2 cameras \(ids \[1, 2\]\): pass camera_id"):
        undistort_image(query, tmp_path / "model")
    out, K = undistort_image(query, tmp_path / "model", camera_id)
    np.testing.assert_array_equal(K, im.K)
    assert out.shape == (im.height, im.width, 3)
    np.testing.assert_array_equal(out, cv2.imread(str(im.path))[..., ::-1])
    with pytest.raises(ValueError, match=r"image must be uint8 RGB of the camera's size"):
        undistort_image(query[:10], tmp_path / "model", camera_id)
    with pytest.raises(ValueError, match="no camera 9"):
        undistort_image(query, tmp_path / "model", camera_id=9)


def test_undistort_refuses_missing_images_and_the_cli(tmp_path, capsys):
    distorted_model(tmp_path, "SIMPLE_RADIAL", (500.0, 320.0, 240.0, -0.1))
    name = sorted(p.name for p in (tmp_path / "images").iterdir())[0]
    (tmp_path / "images" / name).rename(tmp_path / name)
    with pytest.raises(FileNotFoundError, match=rf"1 image\(s\) of the model .* \['{name}'\]"):
        undistort_model(tmp_path / "model", tmp_path / "images", tmp_path / "und")
    assert not (tmp_path / "und").exists()
    (tmp_path / name).rename(tmp_path / "images" / name)
    args = ["undistort", "--model", str(tmp_path / "model"), "--images", str(tmp_path / "images")]
    assert main([*args, "--out", str(tmp_path / "ws")]) == 0
    assert "4 undistorted images" in capsys.readouterr().out
    assert len(load_cameras(tmp_path / "ws" / "sparse")) == 4


def test_sfm_end_to_end_registers_the_images(tmp_path):
    """Six 1024×768 images synthesised by pycolmap (SfM fails at 640×480) through a camera
    with radial distortion; SfM with ``SIMPLE_RADIAL`` returns the undistorted model."""
    rec = synthetic(6, "SIMPLE_RADIAL", (1100.0, 512.0, 384.0, -0.08), points=300)
    image_dir = tmp_path / "images"
    image_dir.mkdir()
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, image_dir)
    model = run_sfm(image_dir, tmp_path / "sfm", camera_model="SIMPLE_RADIAL")
    assert model == tmp_path / "sfm" / "undistorted" / "sparse"
    images = load_cameras(model)
    assert len(images) >= 0.9 * 6
    assert all(im.path.is_file() and im.path.parent == model.parent / "images" for im in images)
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
