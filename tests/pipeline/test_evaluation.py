"""``jaxell.pipeline.evaluation``: the room's split, the headline of frame records (against
numpy's statistics and a direct resampling), the paired difference and the table."""

import numpy as np
import pytest

from jaxell.pipeline import evaluation as ev


def test_room_split_by_trajectory():
    """Three near trajectories train, the fourth near one is the in-distribution test, the far
    one (every fifth) the far test; one trajectory alone is split in halves."""
    from jaxell.data.synth.scenes import ROOM_LOOP, room_trajectory

    ids = list(range(5 * ROOM_LOOP))
    roles, traj = ev.trajectory_split(ids)
    assert traj == {"train": [0, 1, 2], "in_distribution": [3], "far": [4]}
    for i, r in zip(ids, roles, strict=True):
        k, kind = room_trajectory(i)
        assert r == ("far" if kind == "far" else "in_distribution" if k == 3 else "train")
    roles, traj = ev.trajectory_split(list(range(10)))
    assert roles == ["train"] * 5 + ["in_distribution"] * 5 and traj["far"] == []


def _rows(pe, re, group="g"):
    """Frame records with the given errors (None: no pose)."""
    out = []
    for p, r in zip(pe, re, strict=True):
        ok = p is not None
        out.append({"name": f"f{len(out)}", "group": group, "ok": ok, "position_error_m": p,
                    "rotation_error_deg": r, "valid": ok and p < ev.VALID_M and r < ev.VALID_DEG,
                    "localize_ms": 1.0, "predict_ms": 2.0})  # fmt: skip
    return out


def test_pose_summary_matches_numpy_and_counts_failures_as_infinite():
    rng = np.random.default_rng(0)
    pe = list(rng.uniform(0.0, 0.4, 30))
    re = list(rng.uniform(0.0, 30.0, 30))
    pe[3] = re[3] = None  # a frame without a pose
    s = ev.pose_summary([_rows(pe, re)])
    p = np.array([np.inf if x is None else x for x in pe])
    r = np.array([np.inf if x is None else x for x in re])
    assert s["frames"] == 30 and s["localized"] == pytest.approx(29 / 30)
    assert s["median_position_error_m"]["mean"] == pytest.approx(np.median(p), abs=0)
    assert s["median_rotation_error_deg"]["mean"] == pytest.approx(np.median(r), abs=0)
    valid = np.mean((p < 0.2) & (r < 20.0))
    v = s["valid_20cm_20deg"]
    assert v["mean"] == pytest.approx(valid, abs=0) and v["lo"] <= valid <= v["hi"]
    # The interval is about as wide as a binomial one over 30 frames (±1.96 σ).
    sigma = np.sqrt(valid * (1 - valid) / 30)
    assert 0.6 * 3.92 * sigma < v["hi"] - v["lo"] < 1.4 * 3.92 * sigma
    # Over half the frames failed: the median is infinite, reported as None.
    bad = ev.pose_summary([_rows([None] * 3 + [0.1, 0.1], [None] * 3 + [1.0, 1.0])])
    assert bad["median_position_error_m"]["mean"] is None
    assert ev.pose_summary([[]]) == {"frames": 0}


def test_pose_difference_is_paired_and_ratios_the_medians():
    rng = np.random.default_rng(1)
    pe = rng.uniform(0.0, 0.3, 40)
    re = rng.uniform(0.0, 10.0, 40)
    a = _rows(list(pe), list(re))
    b = _rows(list(2 * pe), list(re))  # the same frames, twice the position error
    d = ev.pose_difference([a], [b])
    assert d["position_error_ratio"] == pytest.approx(0.5)
    m = d["median_position_error_m"]
    assert m["mean"] == pytest.approx(np.median(pe) - np.median(2 * pe))
    assert m["hi"] < 0  # paired: every replicate has a smaller median for a
    # A method against itself: a difference of exactly 0 in every replicate.
    same = ev.pose_difference([a], [a])["valid_20cm_20deg"]
    assert same == {"mean": 0.0, "lo": 0.0, "hi": 0.0}
    assert "tie (within noise)" in ev.pose_verdicts(ev.pose_difference([a], [a]))
    assert "predicted better" in ev.pose_verdicts(d)


def test_group_summaries_and_table():
    a = _rows([0.1, 0.3, 0.05, 0.15, None], [1.0, 1.0, 25.0, 2.0, None])
    for r, g in zip(a, ["near", "near", "far", "far", "far"], strict=True):
        r["group"] = g
    runs = {"predicted": [a], "inscribed": [a]}
    summary, diff = ev.group_summaries(runs, [r["group"] for r in a])
    assert list(summary) == ["all", "far", "near"] and set(diff) == {"all", "far", "near"}
    assert summary["near"]["predicted"]["frames"] == 2
    assert summary["near"]["predicted"]["valid_20cm_20deg"]["mean"] == 0.5
    lines = ev.pose_table(summary)
    assert len(lines) == 2 + 6 and lines[2].startswith("| all | predicted | 5 | 0.80 |")
    # far: one of three frames failed: a finite median, an infinite upper bound.
    assert lines[4].startswith("| far | predicted | 3 | 0.67 | 0.150 [0.050, ∞] |")


def test_read_test_detections_matches_frames_by_name(tmp_path):
    """A detector's file keyed by absolute paths of another machine: each test frame gets its
    own boxes; a frame the file does not name gets none."""
    from jaxell.data.types import CalibratedImage
    from jaxell.detections import Detections, save_detections

    cams = [CalibratedImage(f"seq-0{k}/frame-000000.color.png", np.eye(3), np.eye(3),
                            np.zeros(3), 640, 480, None) for k in (1, 2)]  # fmt: skip
    ts = ev.PoseTestSet(None, {}, cams, [[], []], ["seq-01", "seq-02"], {})
    boxes = np.array([[10.0, 20.0, 110.0, 220.0], [5.0, 5.0, 50.0, 60.0]])
    det = Detections(boxes, np.array([3, 7]), np.array([0.9, 0.5]))
    save_detections(tmp_path / "d.json", [("/home/x/chess/seq-01/frame-000000.color.png", det)])
    got = ev.read_test_detections(ts, tmp_path / "d.json", "xyxy")
    np.testing.assert_array_equal(got[0].boxes, boxes)
    np.testing.assert_array_equal(got[0].categories, [3, 7])
    assert len(got[1]) == 0
