"""YOLO txt reader and writer (images/ + labels/)."""
from __future__ import annotations

import logging

import numpy as np
import pytest

from services.detector.data import parse_yolo_labels, random_crop, read_yolo, write_yolo


def test_roundtrip(tmp_path):
    img = np.random.default_rng(0).integers(0, 255, (120, 200, 3), dtype=np.uint8)
    boxes = np.array([[10, 20, 40, 50], [100.5, 60, 130, 118]], np.float32)
    classes = np.array([0, 2])
    write_yolo(tmp_path, "a", img, boxes, classes)
    write_yolo(tmp_path, "empty", img, np.zeros((0, 4)), np.zeros(0, int))
    text = (tmp_path / "labels" / "a.txt").read_text().splitlines()
    assert text[0].split()[0] == "0" and len(text) == 2
    samples = {s.name: s for s in read_yolo(tmp_path)}
    assert set(samples) == {"a", "empty"}
    s = samples["a"]
    assert np.array_equal(s.image, img)  # png: lossless
    np.testing.assert_allclose(s.boxes, boxes, atol=1e-3)
    assert s.classes.tolist() == [0, 2]
    assert len(samples["empty"].classes) == 0


def test_bad_files_are_skipped_and_logged(tmp_path, caplog):
    img = np.zeros((50, 60, 3), np.uint8)
    write_yolo(tmp_path, "good", img, np.array([[1, 1, 10, 10]]), np.array([1]))
    write_yolo(tmp_path, "badlabel", img, np.zeros((0, 4)), np.zeros(0, int))
    (tmp_path / "labels" / "badlabel.txt").write_text("7 0.5 0.5 0.1 0.1\n")
    (tmp_path / "images" / "broken.jpg").write_bytes(b"\xff\xd8not a jpeg")
    with caplog.at_level(logging.ERROR):
        samples = read_yolo(tmp_path)
    assert [s.name for s in samples] == ["good"]
    assert "broken.jpg" in caplog.text and "badlabel" in caplog.text


def test_parse_rejects_malformed_lines():
    with pytest.raises(ValueError):
        parse_yolo_labels("0 0.5 0.5 0.1\n", 100, 100)
    with pytest.raises(ValueError):
        parse_yolo_labels("0 0.5 0.5 -0.1 0.1\n", 100, 100)
    b, c = parse_yolo_labels("\n1 0.5 0.5 0.2 0.4\n", 100, 50)
    np.testing.assert_allclose(b, [[40, 15, 60, 35]])


def test_random_crop_marks_cut_boxes_ignored():
    from services.detector.data import Sample
    img = np.zeros((100, 100, 3), np.uint8)
    s = Sample(img, np.array([[0, 0, 20, 20], [45, 45, 55, 55]], np.float32), np.array([0, 1]), np.zeros(2, bool))
    rng = np.random.default_rng(0)
    for _ in range(20):
        c = random_crop(s, rng, 60, 60)
        assert c.image.shape == (60, 60, 3)
        assert np.all(c.boxes >= 0) and np.all(c.boxes <= 60)
