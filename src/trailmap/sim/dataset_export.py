"""Exporting simulated camera frames and their labels as a YOLO segmentation dataset."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import yaml

from trailmap.classes import CLASS_NAMES, NUM_CLASSES


class DatasetExporter:
    """Writes RGB frames and their labels as a Roboflow-style YOLO segmentation dataset.

    Layout: ``data.yaml``, ``{train,valid,test}/images/*.jpg`` and ``.../labels/*.txt`` with one
    ``class x1 y1 x2 y2 ...`` polygon per line (normalised to [0, 1]), larger regions first so a
    reader that paints polygons in order reproduces nested regions. Split 70/20/10.
    """

    SPLITS = ("train", "valid", "test")
    MARK = "trailmap_export"  # the data.yaml key that marks this exporter's datasets

    @classmethod
    def is_export(cls, root: Path) -> bool:
        """Whether ``root`` is an earlier export: its data.yaml has :attr:`MARK`, or (written
        before the mark) exactly this exporter's classes and split folders."""
        from trailmap.configfile import load_yaml
        from trailmap.errors import TrailmapError

        try:
            data = load_yaml(root / "data.yaml")
        except TrailmapError:
            return False
        return data.get(cls.MARK) is not None or {k: data.get(k) for k in cls._data()} == (
            cls._data())

    @staticmethod
    def _data() -> dict:
        return {
            "train": "../train/images",
            "val": "../valid/images",
            "test": "../test/images",
            "nc": NUM_CLASSES,
            "names": list(CLASS_NAMES),
        }

    def __init__(self, root: Path, prefix: str) -> None:
        self.root = Path(root)
        self.prefix = prefix
        self.count = 0
        self._written: list[Path] = []
        self._created: list[Path] = []
        for d in [self.root] + [
            self.root / s / sub for s in self.SPLITS for sub in ("images", "labels")
        ]:
            missing = [p for p in (d, *d.parents) if not p.exists()]
            d.mkdir(parents=True, exist_ok=True)
            self._created.extend(missing)

    @staticmethod
    def split_of(index: int) -> str:
        k = (index * 7919 + 3) % 10
        return "train" if k < 7 else "valid" if k < 9 else "test"

    @staticmethod
    def polygons(labels: np.ndarray, min_area: float = 12.0) -> list[tuple[int, np.ndarray]]:
        """(class, (K, 2) pixel polygon) per region, largest first."""
        out = []
        for cid in range(NUM_CLASSES):
            mask = (labels == cid).astype(np.uint8)
            if not mask.any():
                continue
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            for c in contours:
                area = cv2.contourArea(c)
                if area < min_area:
                    continue
                poly = cv2.approxPolyDP(c, 0.8, True).reshape(-1, 2)
                if len(poly) >= 3:
                    out.append((area, cid, poly))
        out.sort(key=lambda x: -x[0])
        return [(cid, poly) for _, cid, poly in out]

    def add(self, index: int, rgb: np.ndarray, labels: np.ndarray) -> None:
        split = self.split_of(self.count)
        name = f"{self.prefix}_{index:05d}"
        h, w = labels.shape
        lines = []
        for cid, poly in self.polygons(labels):
            xy = (poly.astype(np.float64) + 0.5) / [w, h]
            lines.append(f"{cid} " + " ".join(f"{v:.5f}" for v in xy.clip(0, 1).ravel()))
        img_path = self.root / split / "images" / f"{name}.jpg"
        lbl_path = self.root / split / "labels" / f"{name}.txt"
        for path, writer in (
            (lbl_path, lambda p: p.write_text("\n".join(lines) + "\n")),
            (
                img_path,
                lambda p: cv2.imwrite(
                    str(p), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95]
                ),
            ),
        ):
            tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
            writer(tmp)
            os.replace(tmp, path)
            self._written.append(path)
        self.count += 1

    def close(self) -> int:
        data = {**self._data(), self.MARK: "trailmap simulate"}
        tmp = self.root / ".data.yaml.tmp"
        tmp.write_text(yaml.safe_dump(data, sort_keys=False))
        os.replace(tmp, self.root / "data.yaml")
        return self.count

    def abort(self) -> None:
        """Remove what this export wrote (folders it created, if left empty)."""
        for p in self._written:
            p.unlink(missing_ok=True)
        for d in sorted(set(self._created), key=lambda p: -len(p.parts)):
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
