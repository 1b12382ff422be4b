"""Reading Roboflow / YOLO segmentation exports: paths, class mapping, rasterisation, errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from trailmap.errors import InputError
from trailmap.perception.dataset import (
    DatasetWarning,
    SegDataset,
    map_class_names,
    rasterise,
    read_data_yaml,
    read_polygons,
)

W, H = 40, 30


def box(c0: int, r0: int, c1: int, r1: int) -> list[float]:
    """Rectangle through the centres of its boundary pixels (columns c0..c1, rows r0..r1),
    normalised as (p + 0.5) / size: the convention of contour-traced exports."""
    x0, x1 = (c0 + 0.5) / W, (c1 + 0.5) / W
    y0, y1 = (r0 + 0.5) / H, (r1 + 0.5) / H
    return [x0, y0, x1, y0, x1, y1, x0, y1]


RECT = box(10, 6, 19, 17)
FULL = [0, 0, 1, 0, 1, 1, 0, 1]
SKY = box(30, 0, 39, 14)


def write_image(path: Path, seed: int) -> np.ndarray:
    rgb = np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return rgb


def write_labels(path: Path, lines: list[tuple[int, list[float]]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{c} " + " ".join(f"{v:.6f}" for v in xy) + "\n"
                            for c, xy in lines))


def make_export(root: Path, names, yaml_paths: dict[str, str] | None = None) -> Path:
    """A Roboflow-style export: data.yaml beside train/ valid/ test/, paths written '../x'."""
    paths = yaml_paths or {"train": "../train/images", "val": "../valid/images",
                           "test": "../test/images"}
    for split, folder in (("train", "train"), ("val", "valid"), ("test", "test")):
        for i in range(2):
            write_image(root / folder / "images" / f"img{i}.png", seed=i + 10 * len(split))
            write_labels(root / folder / "labels" / f"img{i}.txt", [
                (0, FULL),  # trail everywhere first (larger regions first) ...
                (1, RECT),  # ... then a tree trunk rectangle on top
                (3, SKY),  # unmatched "sky"
            ])
    data = {"nc": len(names), "names": names, **paths}
    (root / "data.yaml").write_text(yaml.safe_dump(data))
    return root


NAMES = ["Trail", "tree trunk", "Rough_Trail", "sky"]


def test_reads_roboflow_export_with_relative_paths_and_mapping(tmp_path):
    root = make_export(tmp_path / "export", NAMES)
    with pytest.warns(DatasetWarning, match="sky"):
        spec = read_data_yaml(root)
    assert spec.names == tuple(NAMES)
    assert spec.class_lut.tolist() == [2, 5, 7, 255]
    assert spec.unmatched == ("sky",)
    assert spec.splits["train"] == (root / "train" / "images").resolve()
    assert spec.split_dir("valid") == (root / "valid" / "images").resolve()

    ds = SegDataset.from_export(root, "train", spec=spec)
    assert len(ds) == 2
    rgb, lab = ds[0]
    expect_rgb = np.random.default_rng(10 * 5).integers(0, 256, (H, W, 3), dtype=np.uint8)
    assert np.array_equal(rgb, expect_rgb)  # RGB order preserved through the file
    assert lab.shape == (H, W) and lab.dtype == np.uint8
    expected = np.full((H, W), 2, np.uint8)
    expected[6:18, 10:20] = 5  # painted after the trail polygon: overwrites it
    expected[0:15, 30:40] = 255  # unmatched class -> unknown, also painted in order
    assert np.array_equal(lab, expected)


def test_dict_names_paths_relative_to_yaml_and_explicit_map(tmp_path):
    root = tmp_path / "ds"
    make_export(root, NAMES, {"train": "train/images", "val": "valid/images"})
    data = yaml.safe_load((root / "data.yaml").read_text())
    data["names"] = {i: n for i, n in enumerate(NAMES)}
    (root / "data.yaml").write_text(yaml.safe_dump(data))
    spec = read_data_yaml(root / "data.yaml", class_map={"SKY": "vegetation", "trail": 7},
                          warn=False)
    assert spec.class_lut.tolist() == [7, 5, 7, 6]
    assert spec.unmatched == ()
    assert spec.splits["test"] is not None  # unlisted, but test/images exists
    _, lab = SegDataset.from_export(root, "val", spec=spec)[1]
    assert lab[0, 35] == 6 and lab[10, 12] == 5 and lab[25, 2] == 7


def test_yaml_in_subfolder_resolves_against_its_parent(tmp_path):
    root = make_export(tmp_path / "exp", NAMES, {"train": "train/images"})
    sub = root / "config"
    sub.mkdir()
    (root / "data.yaml").rename(sub / "data.yaml")
    spec = read_data_yaml(sub, warn=False)
    assert spec.splits["train"] == (root / "train" / "images").resolve()


def test_default_name_matching_is_case_space_underscore_insensitive():
    names = ["GRASS", "Rocks", "trail", "Tree-Trunk", "trunk", "rough trail", "roughtrail",
             "Human Made", "bush", "Root", "car"]
    lut, unmatched = map_class_names(names)
    assert lut.tolist() == [0, 1, 2, 5, 5, 7, 7, 4, 6, 3, 255]
    assert unmatched == ("car",)
    with pytest.raises(InputError, match="not a trailmap class"):
        map_class_names(["x"], {"x": "spaceship"})


def test_rasterise_round_trips_contour_polygons():
    """Contours through boundary-pixel centres, normalised as (p + 0.5) / size, come back."""
    lab = np.full((90, 160), 255, np.uint8)
    cv2.rectangle(lab, (0, 40), (159, 89), 2, -1)  # trail, bottom half
    cv2.ellipse(lab, (60, 50), (25, 12), 20.0, 0, 360, 1, -1)  # rock on it
    cv2.rectangle(lab, (120, 5), (140, 70), 5, -1)  # trunk
    polys = []
    for cid in (2, 5, 1):  # larger regions first, as the exporter writes them
        contours, _ = cv2.findContours((lab == cid).astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE)
        for c in contours:
            xy = (c.reshape(-1, 2) + 0.5) / [160, 90]
            polys.append((cid, np.round(xy, 5)))
    out = rasterise(polys, np.arange(8, dtype=np.uint8), 160, 90)
    assert (out == lab).mean() > 0.999
    tri = np.array([[0.1, 0.1], [0.9, 0.1], [0.5, 0.9]])
    area = 0.5 * 0.8 * 0.8 * 400 * 300
    tri_lab = rasterise([(0, tri)], np.array([3], np.uint8), 400, 300)
    assert abs((tri_lab == 3).sum() - area) / area < 0.02


def test_missing_data_yaml(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"empty: no data\.yaml"):
        read_data_yaml(tmp_path / "empty")
    with pytest.raises(InputError, match="folder not found"):
        read_data_yaml(tmp_path / "nowhere")


@pytest.mark.parametrize(("line", "match"), [
    ("0 0.1 0.1 1.2 0.1 0.5 0.9", "outside 0..1"),
    ("0 0.1 0.1 0.9 0.1 0.5", "odd number"),
    ("0 0.5 0.5 0.2 0.2", "bounding box"),
    ("9 0.1 0.1 0.9 0.1 0.5 0.9", "class id 9"),
    ("0 0.1 0.1 abc 0.1 0.5 0.9", "not numbers"),
])
def test_bad_polygon_lines_name_file_and_line(tmp_path, line, match):
    root = make_export(tmp_path / "bad", NAMES)
    lp = root / "train" / "labels" / "img1.txt"
    lp.write_text("2 0.1 0.1 0.9 0.1 0.5 0.9\n" + line + "\n")
    ds = SegDataset.from_export(root, "train", spec=read_data_yaml(root, warn=False))
    with pytest.raises(InputError, match=match) as info:
        ds[1]
    assert f"{lp}:2:" in str(info.value)
    assert "\n" not in str(info.value)


def test_small_overshoot_is_clipped(tmp_path):
    lp = tmp_path / "l.txt"
    lp.write_text("0 -0.0005 0 1.0004 0 1 1\n")
    (_, xy), = read_polygons(lp, 1)
    assert xy.min() == 0.0 and xy.max() == 1.0


def test_missing_split_and_image_without_labels(tmp_path):
    root = make_export(tmp_path / "e", NAMES, {"train": "../train/images", "val": "../nope"})
    spec = read_data_yaml(root, warn=False)
    with pytest.raises(InputError, match="split 'val'"):
        spec.split_dir("val")
    (root / "train" / "labels" / "img0.txt").unlink()
    _, lab = SegDataset.from_export(root, "train", spec=spec)[0]
    assert (lab == 255).all()
