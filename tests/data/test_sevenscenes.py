"""7-Scenes reader on a fixture written as the dataset is distributed."""

import cv2
import numpy as np
import pytest

from jaxell.data.sevenscenes import (
    DEFAULT_K,
    REFERENCE_FRAMES,
    REFERENCE_K,
    SevenScenes,
    read_pose,
)
from tests.data._helpers import rotation_z


def write_pose(path, T):
    # The dataset's own formatting: tab-separated, 7-digit exponent notation, a trailing tab.
    path.write_text("".join("\t".join(f"{v:.7e}" for v in row) + "\t\n" for row in T))


def c2w(angle, centre):
    T = np.eye(4)
    T[:3, :3] = rotation_z(angle) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = centre
    return T


@pytest.fixture
def root(tmp_path):
    scene = tmp_path / "chess"
    for s in (1, 2):
        seq = scene / f"seq-{s:02d}"
        seq.mkdir(parents=True)
        for i in range(2):
            stem = seq / f"frame-{i:06d}"
            write_pose(stem.with_name(stem.name + ".pose.txt"), c2w(0.3 * i + s, [s, i, 1.5]))
            cv2.imwrite(str(stem) + ".color.png", np.full((48, 64, 3), 40 * s, np.uint8))
            depth = np.full((48, 64), 1500, np.uint16)
            depth[0, 0] = 65535
            cv2.imwrite(str(stem) + ".depth.png", depth)
    (scene / "TrainSplit.txt").write_text("sequence1\n")
    (scene / "TestSplit.txt").write_text("sequence2\n\n")
    return tmp_path


def test_reads_frames_and_inverts_the_poses(root):
    train = SevenScenes(root, "chess", "train", width=64, height=48)
    test = SevenScenes(root, "chess", "test", width=64, height=48)
    assert [f.sequence for f in train] == [1, 1] and [f.sequence for f in test] == [2, 2]
    assert len(SevenScenes(root, "chess", "all")) == 4
    f = test[1]
    assert f.index == 1 and f.name == "seq-02/frame-000001.color.png"
    T = c2w(0.3 + 2, [2, 1, 1.5])
    X = np.array([0.3, -0.2, 0.7])
    # x_cam = R X + t must equal the inverse of the camera-to-world transform applied to X.
    x_ref = np.linalg.inv(T) @ np.append(X, 1.0)
    np.testing.assert_allclose(f.R @ X + f.t, x_ref[:3], atol=1e-6)
    im = f.calibrated()
    np.testing.assert_allclose(im.center, [2, 1, 1.5], atol=1e-6)
    np.testing.assert_array_equal(im.K, DEFAULT_K)
    assert f.image()[0, 0].tolist() == [80, 80, 80]
    d = f.depth()
    assert d[0, 0] == 0.0 and d[1, 1] == 1.5
    assert len(train.calibrated_images()) == 2


def test_bad_files_name_the_file_and_line(root):
    scene = root / "chess"
    (scene / "TrainSplit.txt").write_text("sequence1\nseq 2\n")
    with pytest.raises(ValueError, match=r"TrainSplit\.txt: line 2: expected 'sequenceN'"):
        SevenScenes(root, "chess", "train")
    pose = scene / "seq-01" / "frame-000000.pose.txt"
    pose.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(ValueError, match=r"pose\.txt: line 4: a pose file holds 4 lines"):
        read_pose(pose)
    pose.write_text("1 0 0 0\n0 1 x 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(ValueError, match="line 2: non-numeric"):
        read_pose(pose)
    pose.write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(ValueError, match="not a rotation"):
        read_pose(pose)
    (scene / "seq-02" / "frame-000001.color.png").unlink()
    with pytest.raises(FileNotFoundError, match="colour image missing"):
        SevenScenes(root, "chess", "test")
    with pytest.raises(FileNotFoundError, match="7-Scenes scene 'fire'"):
        SevenScenes(root, "fire")
    with pytest.raises(ValueError, match="split must be"):
        SevenScenes(root, "chess", "val")


def test_reference_frame_moves_the_poses_into_the_reference_scene_model(root):
    """``frame="reference"``: a point given in the reference scene model's frame lands where its
    7-Scenes coordinates ``X_7s = R_corr X_ref + t_corr`` land with the dataset's pose; the
    reference frame is Z-up (a level camera looking along the 7-Scenes z axis sees +Z as up);
    the reference calibration is the default; only Chess has a frame."""
    ds = SevenScenes(root, "chess", "all", width=64, height=48)
    ref = SevenScenes(root, "chess", "all", width=64, height=48, frame="reference")
    R_corr, t_corr = REFERENCE_FRAMES["chess"]
    rng = np.random.default_rng(0)
    X_ref = rng.normal(size=(5, 3))
    X_7s = X_ref @ R_corr.T + t_corr
    for a, b in zip(ds, ref, strict=True):
        assert a.name == b.name
        np.testing.assert_allclose(X_ref @ b.R.T + b.t, X_7s @ a.R.T + a.t, atol=1e-12)
        np.testing.assert_allclose(
            b.calibrated().center, R_corr.T @ (a.calibrated().center - t_corr)
        )
        np.testing.assert_array_equal(b.K, REFERENCE_K)
        np.testing.assert_array_equal(a.K, DEFAULT_K)
    # The 7-Scenes world starts at a camera (y down, z forward): identity pose → up is +Z.
    pose = root / "chess" / "seq-01" / "frame-000000.pose.txt"
    write_pose(pose, np.eye(4))
    f = SevenScenes(root, "chess", "train", frame="reference")[0]
    up = f.R.T @ np.array([0.0, -1.0, 0.0])  # the camera's up (−y) in the world
    assert up[2] > np.cos(np.radians(13.0))  # R_corr tilts by 12.1°
    K = np.diag([600.0, 600.0, 1.0])
    assert SevenScenes(root, "chess", "train", K=K, frame="reference")[0].K[0, 0] == 600.0
    with pytest.raises(ValueError, match=r"published a scene frame only for \['chess'\], not for "
                       r"scene 'fire'"):  # fmt: skip
        SevenScenes(root, "fire", frame="reference")
    with pytest.raises(ValueError, match="frame must be 'dataset' or 'reference', got 'ref'"):
        SevenScenes(root, "chess", frame="ref")


def test_comma_separated_pose_files(tmp_path):
    T = c2w(0.7, [0.5, -1.0, 2.0])
    tabs, commas = tmp_path / "a.pose.txt", tmp_path / "b.pose.txt"
    write_pose(tabs, T)
    commas.write_text("".join(", ".join(f"{v:.7e}" for v in row) + ",\n" for row in T))
    for got, want in zip(read_pose(commas), read_pose(tabs), strict=True):
        np.testing.assert_array_equal(got, want)
    R, t = read_pose(commas)
    np.testing.assert_allclose(-R.T @ t, [0.5, -1.0, 2.0], atol=1e-6)
