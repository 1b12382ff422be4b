"""Roboflow / YOLO segmentation exports -> (RGB image, trailmap label image) samples.

Layout: ``data.yaml`` (``names`` as a list or {id: name} dict, ``nc``, ``train``/``val``/``test``
paths to image folders, relative to the yaml or, Roboflow's quirk, written as ``../train/images``
while sitting next to ``train/``), ``<split>/images/*.jpg|png`` and ``<split>/labels/*.txt``.
Each label line is ``class_id x1 y1 x2 y2 ...``: one polygon in normalised image coordinates
(0..1, x right, y down). Polygons are painted in file order (later ones overwrite earlier ones);
pixels covered by none are 255 (unknown, ignored in training and metrics).
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from trailmap.classes import CLASS_NAMES, NUM_CLASSES, UNKNOWN
from trailmap.errors import InputError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
COORD_EPS = 1e-3  # tolerated overshoot of normalised polygon coordinates
_SHIFT = 4  # fixed-point fraction bits of cv2.fillPoly coordinates

_SYNONYMS: dict[int, tuple[str, ...]] = {
    0: ("grass", "lawn", "meadow", "turf"),
    1: ("rock", "stone", "boulder", "rocks", "stones", "boulders"),
    2: ("trail", "path", "footpath", "dirttrail", "smoothtrail", "hikingtrail", "track"),
    3: ("root", "roots", "treeroot", "treeroots"),
    4: ("structure", "humanmade", "manmade", "humanmadestructure", "building", "bench",
        "sign", "bridge", "fence", "stairs", "pole"),
    5: ("treetrunk", "trunk", "tree", "trees", "trunks", "treetrunks"),
    6: ("vegetation", "bush", "bushes", "shrub", "shrubs", "plant", "plants", "foliage",
        "undergrowth"),
    7: ("roughtrail", "roughpath", "rockytrail", "rootytrail"),
}
_IGNORE_NAMES = ("unknown", "unlabeled", "unlabelled", "ignore", "void", "background")


class DatasetWarning(UserWarning):
    """A dataset oddity that does not stop reading (e.g. an unmatched class name)."""


def normalise_name(name: str) -> str:
    """Lower case without spaces, underscores, hyphens or dots ("Tree Trunk" -> "treetrunk")."""
    return re.sub(r"[\s_\-.]+", "", str(name).strip().lower())


DEFAULT_NAME_TABLE: dict[str, int] = {
    **{normalise_name(n): i for i, n in enumerate(CLASS_NAMES)},
    **{s: cid for cid, names in _SYNONYMS.items() for s in names},
    **dict.fromkeys(_IGNORE_NAMES, UNKNOWN),
}


def _lookup_default(name: str) -> int | None:
    key = normalise_name(name)
    if key in DEFAULT_NAME_TABLE:
        return DEFAULT_NAME_TABLE[key]
    if key.endswith("s") and key[:-1] in DEFAULT_NAME_TABLE:
        return DEFAULT_NAME_TABLE[key[:-1]]
    return None


def _target_id(value: str | int, where: str) -> int:
    """A class_map value (trailmap class name or id, 255/"unknown" = ignore) -> class id."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        if 0 <= int(value) < NUM_CLASSES or int(value) == UNKNOWN:
            return int(value)
    elif isinstance(value, str):
        cid = _lookup_default(value)
        if cid is not None:
            return cid
        if value.strip().isdigit():
            return _target_id(int(value), where)
    raise InputError(
        f"{where}: class_map value {value!r} is not a trailmap class; use one of "
        f"{', '.join(CLASS_NAMES)}, an id 0-{NUM_CLASSES - 1}, or 255/'unknown' to ignore"
    )


def map_class_names(names: Sequence[str], class_map: Mapping[str, str | int] | None = None,
                    where: str = "class_map") -> tuple[np.ndarray, tuple[str, ...]]:
    """Map export class names onto trailmap ids.

    ``class_map`` (export name -> trailmap name/id) wins; other names use the default,
    case/space/underscore-insensitive synonym table. Returns a (len(names),) uint8 lookup table
    (255 for unmatched) and the unmatched names.
    """
    explicit = {normalise_name(k): _target_id(v, where) for k, v in (class_map or {}).items()}
    lut = np.full(len(names), UNKNOWN, dtype=np.uint8)
    unmatched = []
    for i, name in enumerate(names):
        cid = explicit.get(normalise_name(name))
        if cid is None:
            cid = _lookup_default(name)
        if cid is None:
            unmatched.append(str(name))
            cid = UNKNOWN
        lut[i] = cid
    return lut, tuple(unmatched)


@dataclass(frozen=True)
class DatasetSpec:
    """A parsed ``data.yaml``: class names, export-id -> trailmap-id table, split folders."""

    yaml_path: Path
    names: tuple[str, ...]
    class_lut: np.ndarray
    unmatched: tuple[str, ...]
    splits: dict[str, Path | None] = field(default_factory=dict)

    def split_dir(self, split: str) -> Path:
        """Image folder (or list file) of ``split`` ("train", "val"/"valid", "test")."""
        key = split_key(split)
        path = self.splits.get(key)
        if path is None:
            listed = ", ".join(k for k, v in self.splits.items() if v is not None) or "none"
            raise InputError(
                f"{self.yaml_path}: split '{split}' is missing or its folder does not exist "
                f"(splits found: {listed}); fix the '{key}:' path in data.yaml"
            )
        return path


def split_key(split: str) -> str:
    s = split.strip().lower()
    return {"valid": "val", "validation": "val"}.get(s, s)


_DATA_YAML_NAMES = ("data.yaml", "data.yml")


def is_export(path: str | Path) -> bool:
    """Whether ``path`` is a segmentation export: its data.yaml / data.yml or a folder with one."""
    path = Path(path)
    if path.is_file():
        return path.suffix in (".yaml", ".yml")
    return any((path / name).is_file() for name in _DATA_YAML_NAMES)


def find_data_yaml(path: str | Path) -> Path:
    """The data.yaml of an export folder (or the yaml file itself)."""
    path = Path(path)
    if path.is_file():
        return path
    for name in _DATA_YAML_NAMES:
        if (path / name).is_file():
            return path / name
    what = "folder not found" if not path.exists() else "no data.yaml in it"
    raise InputError(
        f"{path}: {what}; point at the folder of a Roboflow / YOLO segmentation export "
        f"(the one holding data.yaml)"
    )


def _resolve(yaml_dir: Path, base: Path | None, value: str) -> Path | None:
    """First existing candidate for a split path.

    Relative to the yaml's ``path:`` root and the yaml's folder; a path climbing out with
    ``../`` (Roboflow writes ``../train/images`` next to ``train/``) is tried with the ``../``
    removed first; then relative to the yaml's parent folder.
    """
    p = Path(str(value).strip())
    if p.is_absolute():
        return p if p.exists() else None
    stripped = Path(*[q for q in p.parts if q not in ("..", ".")]) if p.parts else p
    roots = [r for r in (base, yaml_dir) if r is not None]
    if ".." in p.parts:
        candidates = [r / stripped for r in roots] + [r / p for r in roots]
    else:
        candidates = [r / p for r in roots]
    candidates += [yaml_dir.parent / p, yaml_dir.parent / stripped]
    for c in candidates:
        if c.exists():
            return c
    return None


def read_data_yaml(path: str | Path, class_map: Mapping[str, str | int] | None = None,
                   warn: bool = True) -> DatasetSpec:
    """Parse an export's data.yaml (``path``: the export folder or the yaml file)."""
    ypath = find_data_yaml(path)
    try:
        data = yaml.safe_load(ypath.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{ypath}: cannot read this YAML ({first}); fix or re-export it") from None
    if not isinstance(data, dict) or "names" not in data:
        raise InputError(f"{ypath}: no 'names' list of classes; is this a YOLO data.yaml?")
    raw = data["names"]
    if isinstance(raw, dict):
        try:
            ids = sorted(int(k) for k in raw)
        except (TypeError, ValueError):
            raise InputError(f"{ypath}: 'names' keys must be class ids 0..nc-1") from None
        if ids != list(range(len(ids))):
            raise InputError(f"{ypath}: 'names' ids must run 0..{len(ids) - 1} without gaps")
        names = tuple(str(raw[k] if k in raw else raw[str(k)]) for k in ids)
    elif isinstance(raw, (list, tuple)):
        names = tuple(str(n) for n in raw)
    else:
        raise InputError(f"{ypath}: 'names' must be a list or an {{id: name}} mapping")
    nc = data.get("nc")
    if nc is not None and int(nc) != len(names):
        raise InputError(f"{ypath}: nc = {nc} but {len(names)} names are listed; make them agree")
    lut, unmatched = map_class_names(names, class_map, where=str(ypath))
    if warn:
        for name in unmatched:
            warnings.warn(
                f"{ypath}: class {name!r} matches no trailmap class; its pixels become unknown "
                f"(255); map it with class_map to use it",
                DatasetWarning,
                stacklevel=2,
            )
    yaml_dir = ypath.parent.resolve()
    base = None
    if data.get("path"):
        b = Path(str(data["path"]))
        base = b if b.is_absolute() else yaml_dir / b
        if not base.exists():
            base = None
    splits: dict[str, Path | None] = {}
    for key in ("train", "val", "test"):
        value = data.get(key, data.get("valid") if key == "val" else None)
        found = None
        if isinstance(value, (list, tuple)):
            value = value[0] if value else None  # several folders: the first is used
        if value:
            found = _resolve(yaml_dir, base, str(value))
        if found is None and not value:  # unlisted: the conventional folder, if present
            for folder in ((key, "valid") if key == "val" else (key,)):
                if (yaml_dir / folder / "images").is_dir():
                    found = yaml_dir / folder / "images"
                    break
        splits[key] = found
    return DatasetSpec(yaml_path=ypath, names=names, class_lut=lut, unmatched=unmatched,
                       splits=splits)


def list_images(split_path: Path) -> list[Path]:
    """Sorted image files of a split folder, or the paths listed in a .txt list file."""
    if split_path.is_file():
        out = []
        for line in split_path.read_text(encoding="utf-8").splitlines():
            if line.strip():
                p = Path(line.strip())
                out.append(p if p.is_absolute() else split_path.parent / p)
        return out
    return sorted(p for p in split_path.iterdir()
                  if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def label_path_for(image_path: Path) -> Path:
    """YOLO rule: the last ``images`` folder of the path becomes ``labels``, suffix .txt."""
    parts = list(image_path.parts)
    for i in range(len(parts) - 2, -1, -1):
        if parts[i] == "images":
            parts[i] = "labels"
            return Path(*parts).with_suffix(".txt")
    return image_path.parent.parent / "labels" / (image_path.stem + ".txt")


def read_polygons(label_path: Path, num_names: int) -> list[tuple[int, np.ndarray]]:
    """Polygons of one YOLO segmentation label file: [(export class id, (K, 2) xy in 0..1)].

    Raises InputError naming the file and line for malformed lines.
    """
    out: list[tuple[int, np.ndarray]] = []
    try:
        text = label_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{label_path}: cannot read label file ({exc}); re-export it") from None
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        where = f"{label_path}:{lineno}"
        try:
            cls_f = float(fields[0])
            coords = np.array([float(v) for v in fields[1:]], dtype=np.float64)
        except ValueError:
            raise InputError(f"{where}: not numbers; expected 'class_id x1 y1 x2 y2 ...'") from None
        if cls_f != int(cls_f) or not (0 <= int(cls_f) < num_names):
            raise InputError(
                f"{where}: class id {fields[0]} is not one of the {num_names} classes in data.yaml"
            )
        if len(coords) == 4:
            raise InputError(
                f"{where}: a bounding box (class x y w h), not a polygon; export the dataset "
                f"in a YOLO segmentation format"
            )
        if len(coords) % 2:
            raise InputError(f"{where}: odd number of coordinates ({len(coords)}); "
                             f"a polygon needs x y pairs")
        if len(coords) < 6:
            raise InputError(f"{where}: a polygon needs at least 3 points, got {len(coords) // 2}")
        if not np.all(np.isfinite(coords)) or coords.min() < -COORD_EPS or (
            coords.max() > 1 + COORD_EPS
        ):
            raise InputError(
                f"{where}: polygon coordinates outside 0..1 (min {coords.min():.4g}, max "
                f"{coords.max():.4g}); coordinates must be normalised by the image size"
            )
        out.append((int(cls_f), np.clip(coords, 0.0, 1.0).reshape(-1, 2)))
    return out


def rasterise(polygons: Sequence[tuple[int, np.ndarray]], class_lut: np.ndarray, width: int,
              height: int) -> np.ndarray:
    """(height, width) uint8 label image: polygons painted in order, 255 where none covers.

    Normalised (0..1) coordinates scale to pixel edges, so pixel j spans x / width in
    [j, j + 1) / width and x_px = x * width - 0.5 in pixel-centre units; filled with
    ``cv2.fillPoly`` at 1/16 px precision. The fill includes pixels on the boundary, so a
    contour traced through boundary-pixel centres (as the project's exporter writes) comes back
    exactly.
    """
    img = np.full((height, width), UNKNOWN, dtype=np.uint8)
    scale = np.array([width, height], dtype=np.float64)
    for cls, xy in polygons:
        pts = np.round((np.asarray(xy, np.float64) * scale - 0.5) * (1 << _SHIFT))
        cv2.fillPoly(img, [pts.astype(np.int32).reshape(-1, 1, 2)], int(class_lut[cls]),
                     cv2.LINE_8, _SHIFT)
    return img


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB image (raises InputError if unreadable)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"{path}: cannot read this image; replace or remove it")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class SegDataset(Sequence):
    """Indexable (rgb (H, W, 3) uint8 RGB, labels (H, W) uint8 trailmap ids) samples."""

    def __init__(self, images: Sequence[Path], class_lut: np.ndarray, num_names: int,
                 name: str = "") -> None:
        self.images = list(images)
        self.class_lut = np.asarray(class_lut, dtype=np.uint8)
        self.num_names = int(num_names)
        self.name = name

    @classmethod
    def from_export(cls, dataset_dir: str | Path, split: str,
                    class_map: Mapping[str, str | int] | None = None,
                    spec: DatasetSpec | None = None) -> SegDataset:
        """One split of an export; InputError when the split has no images."""
        spec = spec or read_data_yaml(dataset_dir, class_map)
        folder = spec.split_dir(split)
        images = list_images(folder)
        if not images:
            raise InputError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)}) in split "
                             f"'{split}'; check data.yaml")
        return cls(images, spec.class_lut, len(spec.names), name=f"{spec.yaml_path}:{split}")

    def __len__(self) -> int:
        return len(self.images)

    def labels_for(self, i: int, width: int, height: int) -> np.ndarray:
        """Label image of sample ``i`` at the given size (all 255 if it has no label file)."""
        lp = label_path_for(self.images[i])
        polys = read_polygons(lp, self.num_names) if lp.is_file() else []
        return rasterise(polys, self.class_lut, width, height)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        rgb = read_rgb(self.images[i])
        return rgb, self.labels_for(i, rgb.shape[1], rgb.shape[0])

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for i in range(len(self)):
            yield self[i]


def optional_split(dataset_dir: str | Path, spec: DatasetSpec, split: str) -> SegDataset | None:
    """A split of the export if data.yaml lists an existing folder (or list file) for it that
    holds images, else None (no InputError for a missing or empty split)."""
    if not split or spec.splits.get(split_key(split)) is None:
        return None
    if not list_images(spec.split_dir(split)):
        return None
    return SegDataset.from_export(dataset_dir, split, spec=spec)
