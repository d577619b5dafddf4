"""Detector files as real detectors write them: Detectron2 / the reference code (``score``, xyxy),
OA-SLAM's YOLOv5 (``detection_score``, xyxy), YOLO exports (``confidence``), flat COCO results
(``image_id``, xywh) with the COCO annotation file's image names; boxes on the image border."""

import json

import numpy as np
import pytest

from jaxell.detections import Detections, find_detections, load_detections


def write(tmp_path, obj, name="dets.json"):
    p = tmp_path / name
    p.write_text(json.dumps(obj))
    return p


# One image of 640×480, three detections; the third touches the right and bottom borders.
BOXES_XYXY = [[10.0, 20.0, 110.0, 220.0], [0.0, 0.0, 35.5, 40.0], [600.0, 400.0, 640.0, 480.0]]
CATS = [3, 7, 3]
SCORES = [0.91, 0.5, 0.25]


def per_image(score_key, bbox_format="xyxy", name="/data/chess/seq-03/frame-000010.color.png"):
    boxes = BOXES_XYXY
    if bbox_format == "xywh":
        boxes = [[x0, y0, x1 - x0, y1 - y0] for x0, y0, x1, y1 in boxes]
    dets = [
        {"category_id": c, score_key: s, "bbox": b}
        for b, c, s in zip(boxes, CATS, SCORES, strict=True)
    ]
    return [{"file_name": name, "detections": dets}, {"file_name": "empty.png", "detections": []}]


@pytest.mark.parametrize(
    "score_key, bbox_format",
    [("score", "xyxy"), ("detection_score", "xyxy"), ("confidence", "xywh"), ("score", "xywh")],
    ids=["detectron2", "oa-slam", "yolo", "coco-grouped"],
)
def test_each_detector_layout_reads_the_same_detections(tmp_path, score_key, bbox_format):
    table = load_detections(write(tmp_path, per_image(score_key, bbox_format)), bbox_format)
    d = table["/data/chess/seq-03/frame-000010.color.png"]
    np.testing.assert_allclose(d.boxes, BOXES_XYXY)  # the border box is kept as given
    np.testing.assert_array_equal(d.categories, CATS)
    np.testing.assert_allclose(d.scores, SCORES)
    assert len(table["empty.png"]) == 0


def test_flat_coco_results_with_the_annotation_files_image_names(tmp_path):
    coco = write(
        tmp_path,
        {"images": [{"id": 42, "file_name": "a.jpg", "width": 640, "height": 480},
                    {"id": 7, "file_name": "b.jpg", "width": 640, "height": 480},
                    {"id": 9, "file_name": "none.jpg", "width": 640, "height": 480}],
         "annotations": [], "categories": [{"id": 3, "name": "chair"}]},
        "instances_val.json",
    )  # fmt: skip
    results = [
        {"image_id": 42, "category_id": 3, "bbox": [10.0, 20.0, 100.0, 200.0], "score": 0.9},
        {"image_id": 7, "category_id": 7, "bbox": [600.0, 400.0, 40.0, 80.0], "score": 0.3},
        {"image_id": 42, "category_id": 7, "bbox": [0.0, 0.0, 35.5, 40.0], "score": 0.6},
    ]
    path = write(tmp_path, results)
    for names in (coco, {42: "a.jpg", 7: "b.jpg"}, {"42": "a.jpg", "7": "b.jpg"}):
        table = load_detections(path, image_names=names)
        assert sorted(table) == ["a.jpg", "b.jpg"]
        np.testing.assert_allclose(table["a.jpg"].boxes, [BOXES_XYXY[0], BOXES_XYXY[1]])
        np.testing.assert_array_equal(table["a.jpg"].categories, [3, 7])
        np.testing.assert_allclose(table["a.jpg"].scores, [0.9, 0.6])
        np.testing.assert_allclose(table["b.jpg"].boxes, [BOXES_XYXY[2]])
    with pytest.raises(ValueError, match=r"dets\.json: flat COCO results .* pass image_names"):
        load_detections(path)
    with pytest.raises(ValueError, match=r"dets\.json: entry 1: image_id 7 is not in image_names"):
        load_detections(path, image_names={42: "a.jpg"})


def test_unknown_score_keys_are_refused_unless_scores_are_absent(tmp_path):
    path = write(tmp_path, per_image("prob"))
    with pytest.raises(ValueError, match=r"entry 0, detection 0: no score: its keys are "
                       r"\['bbox', 'category_id', 'prob'\].*scores_absent=True"):  # fmt: skip
        load_detections(path, "xyxy")
    d = load_detections(path, "xyxy", scores_absent=True)
    np.testing.assert_array_equal(d["empty.png"].scores, [])
    np.testing.assert_array_equal(next(iter(d.values())).scores, [1.0, 1.0, 1.0])


def test_find_detections_matches_paths_of_another_machine(tmp_path):
    table = load_detections(write(tmp_path, per_image("score")), "xyxy")
    d = find_detections(table, "seq-03/frame-000010.color.png")
    assert d is table["/data/chess/seq-03/frame-000010.color.png"]
    assert find_detections(table, "frame-000010.color.png") is d
    assert find_detections(table, "seq-01/frame-000011.color.png") is None
    two = {"/x/seq-01/f.png": d, "/x/seq-02/f.png": d}
    assert find_detections(two, "seq-02/f.png") is d
    with pytest.raises(ValueError, match="'f.png' matches 2 entries"):
        find_detections(two, "f.png")
    # Another sequence's frame of the same file name is not this frame (7-Scenes names every
    # sequence's frames alike); a file of bare names or shorter paths still matches.
    assert find_detections({"/x/seq-01/f.png": d}, "seq-02/f.png") is None
    assert find_detections({"f.png": d}, "seq-02/f.png") is d
    assert find_detections({"chess/seq-02/f.png": d}, "seq-02/f.png") is d
    assert find_detections({"seq-02/f.png": d}, "/data/chess/seq-02/f.png") is d


def test_detections_keep_border_boxes():
    d = Detections([[-0.5, -0.5, 640.0, 480.0]], [1], [1.0])
    np.testing.assert_array_equal(d.boxes, [[-0.5, -0.5, 640.0, 480.0]])
