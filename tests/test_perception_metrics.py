"""Segmentation metrics on crafted confusions, evaluation over samples and export folders."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from rich.console import Console

from trailmap.perception.metrics import (
    SCARCE_SHARE,
    confusion_matrix,
    evaluate_dataset,
    evaluate_segmenter,
    metrics_from_confusion,
    metrics_table,
)
from trailmap.perception.segmenter import Segmentation, Segmenter


def test_confusion_and_hand_computed_iou():
    gt = np.array([[0, 0, 0, 2], [2, 2, 255, 1]], np.uint8)
    pr = np.array([[0, 0, 2, 2], [2, 255, 0, 2]], np.uint8)
    conf = confusion_matrix(gt, pr)
    assert conf.shape == (8, 9) and conf.sum() == 7  # the 255 ground-truth pixel is ignored
    assert conf[0, 0] == 2 and conf[0, 2] == 1
    assert conf[2, 2] == 2 and conf[2, 8] == 1  # predicted unknown: a miss, no false positive
    assert conf[1, 2] == 1
    m = metrics_from_confusion(conf)
    # grass: TP 2, FN 1, FP 0 -> 2/3; trail: TP 2, FN 1, FP 2 -> 2/5; rock: TP 0 -> 0
    assert m.iou[0] == pytest.approx(2 / 3)
    assert m.iou[2] == pytest.approx(2 / 5)
    assert m.iou[1] == 0.0
    assert np.isnan(m.iou[3:]).all()  # neither labelled nor predicted
    assert m.miou == pytest.approx((2 / 3 + 2 / 5 + 0) / 3)
    assert m.pixel_accuracy == pytest.approx(4 / 7)
    assert m.support.tolist()[:3] == [3, 1, 3]
    d = m.as_dict()
    assert d["iou"]["trail"] == pytest.approx(0.4) and d["iou"]["root"] is None


def test_false_positive_of_absent_class_counts():
    gt = np.array([0, 0, 0, 0])
    pr = np.array([0, 0, 0, 6])
    m = metrics_from_confusion(confusion_matrix(gt, pr))
    assert m.iou[6] == 0.0 and m.miou == pytest.approx((3 / 4 + 0) / 2)
    square = metrics_from_confusion(np.diag([5, 0, 5, 0, 0, 0, 0, 0]))
    assert square.miou == 1.0 and square.pixel_accuracy == 1.0


def test_scarce_classes_are_flagged_and_left_out_of_the_second_miou():
    n = 100_000
    few = int(SCARCE_SHARE * n) - 1  # just under the share
    conf = np.zeros((8, 8), np.int64)
    conf[0, 0], conf[2, 2] = n // 2, n // 2 - few - 10
    conf[7, 7], conf[7, 0] = 1, few - 1  # rough trail: `few` pixels, one found
    conf[0, 4] = 10  # structure: none labelled, 10 predicted
    m = metrics_from_confusion(conf)
    assert m.scarce.tolist() == [False, True, False, True, True, True, True, True]
    assert m.iou[4] == 0.0 and m.iou[7] < 0.05
    assert m.miou < 0.6  # the four present classes, two of them near 0
    assert m.miou_supported == pytest.approx(np.mean(m.iou[[0, 2]]))
    d = m.as_dict()
    assert d["scarce"][:2] == ["rock", "root"] and "rough_trail" in d["scarce"]
    assert d["miou_supported"] == pytest.approx(m.miou_supported)
    console = Console(width=100, record=True)
    console.print(metrics_table(m))
    text = console.export_text()
    assert "rough_trail (scarce)" in text and "mIoU without scarce" in text
    assert "grass (scarce)" not in text
    conf[7, 7] = 1000  # enough pixels: no longer scarce
    assert not metrics_from_confusion(conf).scarce[7]
    plain = Console(width=100, record=True)
    plain.print(metrics_table(metrics_from_confusion(np.diag([5, 5, 5, 5, 5, 5, 5, 5]))))
    assert "scarce" not in plain.export_text()


class ColourSegmenter(Segmenter):
    """Rule-based segmenter: green-dominant pixels grass (0), the rest trail (2)."""

    name = "colour"

    def segment(self, rgb):
        g = rgb[:, :, 1].astype(int) > rgb[:, :, 0].astype(int)
        labels = np.where(g, 0, 2).astype(np.uint8)
        return Segmentation(labels, np.ones(labels.shape, np.float32))


def test_evaluate_segmenter_and_dataset(tmp_path):
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[:, :3] = (20, 200, 20)
    rgb[:, 3:] = (150, 100, 60)
    truth = np.full((4, 6), 2, np.uint8)
    truth[:, :2] = 0  # column 2 is green but labelled trail -> a grass false positive
    truth[0, 0] = 255
    m = evaluate_segmenter(ColourSegmenter(), [(rgb, truth), (rgb, truth)])
    assert m.num_images == 2 and m.num_pixels == 2 * 23
    assert m.iou[0] == pytest.approx(7 / 11)  # TP 7, FP 4
    assert m.iou[2] == pytest.approx(12 / 16)
    text = Console(record=True, width=100)
    text.print(metrics_table(m, "colour"))
    out = text.export_text()
    assert "mIoU" in out and "63.6" in out and "75.0" in out

    import cv2

    (tmp_path / "test" / "images").mkdir(parents=True)
    (tmp_path / "test" / "labels").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "test" / "images" / "a.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    (tmp_path / "test" / "labels" / "a.txt").write_text(
        "0 0 0 0.5 0 0.5 1 0 1\n1 0.5 0 1 0 1 1 0.5 1\n")
    (tmp_path / "data.yaml").write_text(yaml.safe_dump(
        {"names": ["Grass", "Trail"], "nc": 2, "test": "../test/images"}))
    md = evaluate_dataset(ColourSegmenter(), tmp_path, "test")
    assert md.num_images == 1 and md.pixel_accuracy == 1.0 and md.miou == 1.0


@pytest.mark.parametrize("yaml_name", ["data.yaml", "data.yml"])
@pytest.mark.parametrize("as_file", [False, True])
def test_evaluate_all_splits_finds_the_yaml_like_one_split(tmp_path, yaml_name, as_file):
    import warnings

    import cv2

    from trailmap.perception.dataset import DatasetWarning

    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[:, :3] = (20, 200, 20)
    rgb[:, 3:] = (150, 100, 60)
    label = "0 0 0 0.5 0 0.5 1 0 1\n1 0.5 0 1 0 1 1 0.5 1\n"
    for folder, n in (("train", 2), ("test", 1)):
        (tmp_path / folder / "images").mkdir(parents=True)
        (tmp_path / folder / "labels").mkdir(parents=True)
        for i in range(n):
            cv2.imwrite(str(tmp_path / folder / "images" / f"{i}.png"),
                        cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            (tmp_path / folder / "labels" / f"{i}.txt").write_text(label)
    (tmp_path / "valid" / "images").mkdir(parents=True)  # a split without images: skipped
    (tmp_path / "valid" / "images" / "notes.txt").write_text("no images here")
    (tmp_path / yaml_name).write_text(yaml.safe_dump(
        {"names": ["Grass", "Trail", "Sky"], "nc": 3, "train": "../train/images",
         "val": "../valid/images", "test": "../test/images"}))
    target = tmp_path / yaml_name if as_file else tmp_path
    with pytest.warns(DatasetWarning, match="Sky"):
        one = evaluate_dataset(ColourSegmenter(), target, "test")
    assert one.num_images == 1 and one.miou == 1.0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        every = evaluate_dataset(ColourSegmenter(), target, "all")
    assert len(caught) == 1 and caught[0].category is DatasetWarning  # data.yaml read once
    assert every.num_images == 3 and every.miou == 1.0
    np.testing.assert_array_equal(every.confusion, 3 * one.confusion)
