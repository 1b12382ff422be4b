"""trailnet: architecture, checkpoint format and loading errors, training, resume, segmenters."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from trailmap.classes import CLASS_NAMES
from trailmap.errors import ConfigError, InputError
from trailmap.perception.dataset import SegDataset, rasterise
from trailmap.perception.params import SegmenterParams, TrainParams
from trailmap.perception.segmenter import (
    LabelsSegmenter,
    TrailnetSegmenter,
    make_segmenter,
)
from trailmap.perception.trailnet import (
    build_model,
    count_parameters,
    load_checkpoint,
    make_checkpoint,
    save_checkpoint,
)
from trailmap.perception.train import augment, lovasz_softmax, train_segmenter
from trailmap.types import CameraIntrinsics, RGBDFrame

torch.set_num_threads(1)

W, H = 64, 48
COLORS = {0: (60, 170, 60), 1: (128, 128, 128), 2: (150, 110, 70)}  # grass, rock, trail (RGB)


def make_colour_export(root: Path, n_train: int = 12, n_val: int = 4, seed: int = 0) -> Path:
    """Tiny export: grass | trail split by a slanted line, a rock triangle; colour-coded."""
    rng = np.random.default_rng(seed)
    for split, n in (("train", n_train), ("valid", n_val)):
        (root / split / "images").mkdir(parents=True)
        (root / split / "labels").mkdir(parents=True)
        for i in range(n):
            x_top, x_bot = rng.uniform(0.3, 0.7, 2)
            cx, cy, r = rng.uniform(0.25, 0.75), rng.uniform(0.3, 0.7), rng.uniform(0.12, 0.2)
            polys = [(0, [0, 0, x_top, 0, x_bot, 1, 0, 1]),
                     (2, [x_top, 0, 1, 0, 1, 1, x_bot, 1]),
                     (1, [cx - r, cy + r, cx + r, cy + r, cx, cy - r])]
            lab = rasterise([(c, np.reshape(xy, (-1, 2))) for c, xy in polys],
                            np.array([0, 1, 2], np.uint8), W, H)
            img = np.zeros((H, W, 3), np.uint8)
            for c, col in COLORS.items():
                img[lab == c] = col
            img = np.clip(img + rng.normal(0, 12, img.shape), 0, 255).astype(np.uint8)
            cv2.imwrite(str(root / split / "images" / f"{i:03d}.png"),
                        cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            (root / split / "labels" / f"{i:03d}.txt").write_text("".join(
                f"{c} " + " ".join(f"{v:.5f}" for v in xy) + "\n" for c, xy in polys))
    (root / "data.yaml").write_text(yaml.safe_dump({
        "names": ["grass", "rock", "trail"], "nc": 3,
        "train": "../train/images", "val": "../valid/images"}))
    return root


FAST = {"batch_size": 4, "lr": 1e-2, "input_size": (W, H)}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = make_colour_export(tmp_path_factory.mktemp("colours") / "export")
    out = root.parent / "model.pt"
    events = []
    report = train_segmenter(root, out, TrainParams(epochs=8, **FAST), progress=events.append)
    return root, out, report, events


def test_param_count_and_any_input_size():
    model = build_model().eval()
    assert 100_000 < count_parameters(model) <= 2_000_000
    with torch.inference_mode():
        assert model(torch.zeros(1, 3, 45, 70)).shape == (1, 8, 45, 70)
        assert model(torch.zeros(2, 3, 48, 64), output_size=(90, 120)).shape == (2, 8, 90, 120)


def test_training_lowers_loss_and_writes_weights_only_checkpoint(trained):
    root, out, report, events = trained
    losses = [h.train_loss for h in report.history]
    assert len(losses) == 8 and report.start_epoch == 0
    assert losses[-1] < 0.5 * losses[0]
    assert report.valid is not None and report.valid.pixel_accuracy > 0.6  # majority ~ 0.45
    assert report.test is None and report.num_train == 12 and report.num_val == 4
    assert report.state_path.is_file()
    phases = [e.phase for e in events]
    assert phases.count("epoch") == 8 and phases[-1] == "done"
    assert sum(p == "train" for p in phases) == 8 * 3  # 12 images, batch 4
    loads = [e for e in events if e.phase == "load"]
    assert [e.step for e in loads] == list(range(1, 17)) and loads[-1].steps == 16
    assert {e.epoch for e in loads} == {0}
    # epochs count from 1; batches done so far = (epoch - 1) * steps + step
    trains = [e for e in events if e.phase == "train"]
    assert [(e.epoch, e.step, e.steps) for e in trains] == [
        (k, b, 3) for k in range(1, 9) for b in range(1, 4)]
    assert [e.epoch for e in events if e.phase == "epoch"] == list(range(1, 9))
    vals = [e for e in events if e.phase == "val"]
    assert [e.epoch for e in vals] == list(range(1, 9))
    assert all(e.metrics is not None for e in vals)  # only "val" and "eval" carry metrics
    assert all(e.metrics is None for e in events if e.phase in ("load", "train", "epoch"))
    assert [(e.epoch, e.metrics is not None) for e in events if e.phase == "eval"] == [(8, True)]

    raw = torch.load(out, weights_only=True)
    assert raw["architecture"] == "trailnet"
    assert raw["class_names"] == list(CLASS_NAMES)
    assert raw["channel_order"] == "RGB" and raw["input_size"] == [W, H]
    assert len(raw["mean"]) == 3 and len(raw["std"]) == 3
    assert raw["metadata"]["epochs"] == 8 and raw["metadata"]["export_names"][1] == "rock"

    seg = TrailnetSegmenter(out)
    rgb, lab = SegDataset.from_export(root, "val")[0]
    result = seg.segment(rgb)
    assert result.labels.shape == lab.shape and result.labels.dtype == np.uint8
    assert result.confidence.dtype == np.float32
    assert ((result.confidence > 0) & (result.confidence <= 1)).all()
    assert (result.labels == lab).mean() > 0.6
    batch = seg.segment_batch([rgb, rgb[:40, :50].copy(), rgb])
    assert np.array_equal(batch[0].labels, result.labels)
    assert batch[1].labels.shape == (40, 50)


def test_resume_continues_from_saved_epoch(tmp_path):
    root = make_colour_export(tmp_path / "export", n_train=8, n_val=2)
    params = TrainParams(epochs=4, **FAST)
    full = train_segmenter(root, tmp_path / "full.pt", params)

    class Interrupt(Exception):
        pass

    def stop_after_two(event):
        if event.phase == "epoch" and event.epoch == 2:
            raise Interrupt

    with pytest.raises(Interrupt):
        train_segmenter(root, tmp_path / "resumed.pt", params, progress=stop_after_two)
    assert not (tmp_path / "resumed.pt").exists()
    state = torch.load(tmp_path / "resumed.pt.state.pt", weights_only=True)
    assert state["epoch"] == 2

    resumed = train_segmenter(root, tmp_path / "resumed.pt", params.model_copy(
        update={"resume": True}))
    assert resumed.start_epoch == 2 and len(resumed.history) == 4
    assert [h.epoch for h in resumed.history] == [1, 2, 3, 4]
    a = torch.load(tmp_path / "full.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "resumed.pt", weights_only=True)["state_dict"]
    for k in a:  # seeded per epoch: the resumed run ends where the uninterrupted one did
        assert torch.allclose(a[k].float(), b[k].float(), atol=1e-5), k
    assert resumed.history[-1].train_loss == pytest.approx(full.history[-1].train_loss)

    with pytest.raises(InputError, match=r"different training settings \(lr\)"):
        train_segmenter(root, tmp_path / "resumed.pt", params.model_copy(
            update={"resume": True, "lr": 0.5}))
    with pytest.raises(ConfigError, match="bogus"):
        train_segmenter(root, tmp_path / "x.pt", TrainParams(epochs=1, hparams={"bogus": 1}))


def test_augment_noise_rotation_flip():
    rng = np.random.default_rng(0)
    rgb = np.full((60, 80, 3), 100, np.uint8)
    lab = np.full((60, 80), 2, np.uint8)
    only_noise = TrainParams(rotation_deg=0, shear_deg=0, hflip=False, brightness=0,
                             contrast=0)
    for seed in range(5):
        a, la = augment(rgb, lab, np.random.default_rng(seed), only_noise)
        changed = (a != 100).any(axis=2)
        assert changed.sum() <= 0.0018 * 60 * 80
        assert set(np.unique(a[changed]).tolist()) <= {0, 255}
        assert (la == 2).all()
    rot = TrainParams(rotation_deg=13, shear_deg=4, hflip=False, brightness=0, contrast=0,
                      noise_fraction=0)
    a, la = augment(rgb, lab, rng, rot)
    assert la[0, 0] == 255 or la[0, -1] == 255  # rotated-in corners are ignored ...
    inner = cv2.erode((la == 255).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert inner.any() and (a[inner] == 0).all() and la[30, 40] == 2  # ... black in the image
    a1, _ = augment(rgb, lab, np.random.default_rng(7), TrainParams())
    a2, _ = augment(rgb, lab, np.random.default_rng(7), TrainParams())
    assert np.array_equal(a1, a2)
    half = np.zeros((4, 6), np.uint8)
    half[:, :3] = 1
    flip = TrainParams(rotation_deg=0, shear_deg=0, brightness=0, contrast=0, noise_fraction=0)
    img = np.repeat(half[:, :, None] * 200, 3, axis=2).astype(np.uint8)
    flipped = [augment(img, half, np.random.default_rng(s), flip) for s in range(8)]
    assert any(np.array_equal(lb, half[:, ::-1]) for _, lb in flipped)
    assert all(np.array_equal(im[:, :, 0] == 200, lb == 1) for im, lb in flipped)


def test_augment_hue_and_saturation_change_colours_not_labels():
    rgb = np.zeros((20, 30, 3), np.uint8)
    rgb[:, :15] = (40, 160, 60)  # green
    rgb[:, 15:] = (128, 128, 128)  # grey: no saturation, so no hue to shift
    lab = np.where(np.arange(30)[None, :] < 15, 0, 1).repeat(20, axis=0).astype(np.uint8)
    plain = dict(rotation_deg=0, shear_deg=0, hflip=False, brightness=0, contrast=0,
                 noise_fraction=0)
    same, _ = augment(rgb, lab, np.random.default_rng(0), TrainParams(**plain))
    assert np.array_equal(same, rgb)
    hues, sats = [], []
    for seed in range(12):
        a, la = augment(rgb, lab, np.random.default_rng(seed),
                        TrainParams(**plain, hue=0.05, saturation=0.5))
        assert np.array_equal(la, lab)
        assert np.abs(a[:, 15:].astype(int) - 128).max() <= 1  # grey stays grey
        h, s, _ = cv2.cvtColor(a[:1, :1], cv2.COLOR_RGB2HSV)[0, 0]
        hues.append(int(h))
        sats.append(int(s))
    h0 = int(cv2.cvtColor(rgb[:1, :1], cv2.COLOR_RGB2HSV)[0, 0, 0])
    assert max(abs(h - h0) for h in hues) <= round(0.05 * 180) + 1
    assert len(set(hues)) > 3  # the green's hue moves
    s0 = int(cv2.cvtColor(rgb[:1, :1], cv2.COLOR_RGB2HSV)[0, 0, 1])
    assert min(sats) < s0 < max(sats) and max(abs(v - s0) for v in sats) <= 0.5 * s0 + 1


def test_lovasz_softmax_is_one_minus_iou_on_hard_predictions():
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 4, (2, 16, 20))
    pred = labels.copy()
    flip = rng.random(labels.shape) < 0.3
    pred[flip] = rng.integers(0, 4, int(flip.sum()))
    labels[0, :2] = 255  # ignored pixels
    logits = torch.nn.functional.one_hot(torch.from_numpy(pred), 5).permute(0, 3, 1, 2) * 40.0
    keep = labels != 255
    ious = [((pred == c) & (labels == c) & keep).sum()
            / (((pred == c) | (labels == c)) & keep).sum() for c in np.unique(labels[keep])]
    got = float(lovasz_softmax(logits.float(), torch.from_numpy(labels)))
    assert got == pytest.approx(1.0 - float(np.mean(ious)), abs=1e-5)
    x = torch.zeros(1, 5, 4, 4, requires_grad=True)
    y = torch.full((1, 4, 4), 2)
    loss = lovasz_softmax(x, y)
    loss.backward()
    assert float(loss.detach()) > 0.5 and x.grad[0, 2].sum() < 0  # raising the true class lowers it
    assert float(lovasz_softmax(x.detach(), torch.full((1, 4, 4), 255))) == 0.0


@pytest.fixture()
def saved_model(tmp_path):
    torch.manual_seed(0)
    model = build_model().eval()
    path = tmp_path / "m.pt"
    save_checkpoint(make_checkpoint(model, {}, input_size=(W, H)), path)
    return model, path


def _one_line(exc: pytest.ExceptionInfo, path: Path) -> None:
    msg = str(exc.value)
    assert str(path) in msg and "\n" not in msg


def test_model_file_errors(tmp_path, saved_model):
    model, good = saved_model
    missing = tmp_path / "nope.pt"
    with pytest.raises(InputError, match="not found") as e:
        load_checkpoint(missing)
    _one_line(e, missing)

    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(InputError, match="not a torch checkpoint") as e:
        load_checkpoint(corrupt)
    _one_line(e, corrupt)

    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:5000])
    with pytest.raises(InputError, match="not a readable") as e:
        load_checkpoint(truncated)
    _one_line(e, truncated)

    pickled = tmp_path / "pickled.pt"
    torch.save({"state_dict": {}, "architecture": "trailnet", "x": Path("/")}, pickled)
    with pytest.raises(InputError, match="weights_only") as e:
        load_checkpoint(pickled)
    _one_line(e, pickled)

    other = make_checkpoint(build_model(hparams={"widths": [32, 64, 128]}), {},
                            input_size=(W, H))
    del other["hparams"]  # claims default hparams, carries other weights
    wrong = tmp_path / "wrong.pt"
    torch.save(other, wrong)
    with pytest.raises(InputError, match="do not match the trailnet architecture") as e:
        load_checkpoint(wrong)
    _one_line(e, wrong)

    foreign = make_checkpoint(model, {}, input_size=(W, H))
    foreign["architecture"] = "yolov8n-seg"
    fpath = tmp_path / "foreign.pt"
    torch.save(foreign, fpath)
    with pytest.raises(InputError, match="yolov8n-seg") as e:
        load_checkpoint(fpath)
    _one_line(e, fpath)

    with pytest.raises(InputError, match="not found"):
        make_segmenter(SegmenterParams(model=missing))


def test_channel_order_and_min_confidence(tmp_path, saved_model):
    model, rgb_path = saved_model
    bgr_ckpt = make_checkpoint(model, {}, input_size=(W, H), channel_order="BGR")
    bgr_path = tmp_path / "bgr.pt"
    save_checkpoint(bgr_ckpt, bgr_path)
    img = np.random.default_rng(1).integers(0, 256, (50, 70, 3), dtype=np.uint8)
    a = TrailnetSegmenter(rgb_path).segment(img)
    # the segmenter takes RGB and hands a BGR-trained net the channels reversed
    b = TrailnetSegmenter(bgr_path).segment(img)
    c = TrailnetSegmenter(rgb_path).segment(np.ascontiguousarray(img[:, :, ::-1]))
    np.testing.assert_allclose(b.confidence, c.confidence, rtol=1e-5, atol=1e-7)
    assert np.array_equal(b.labels, c.labels)
    assert not np.allclose(b.confidence, a.confidence, rtol=1e-5, atol=1e-7)
    thr = float(np.median(a.confidence))
    m = TrailnetSegmenter(rgb_path, min_confidence=thr).segment(img)
    low = a.confidence < thr
    assert low.any() and (m.labels[low] == 255).all()
    assert np.array_equal(m.labels[~low], a.labels[~low])
    three = make_checkpoint(build_model(hparams={"num_classes": 3}), {"num_classes": 3},
                            input_size=(W, H), class_names=("trunk", "trail", "rough"),
                            class_ids=(5, 2, 7))
    save_checkpoint(three, tmp_path / "three.pt")
    out3 = TrailnetSegmenter(tmp_path / "three.pt").segment(img)
    assert set(np.unique(out3.labels).tolist()) <= {2, 5, 7}
    fixed = TrailnetSegmenter(rgb_path, input_size=(32, 24))
    assert fixed.segment(img).labels.shape == (50, 70)
    prints = {TrailnetSegmenter(rgb_path).fingerprint(), TrailnetSegmenter(bgr_path).fingerprint(),
              fixed.fingerprint(), TrailnetSegmenter(rgb_path, min_confidence=0.5).fingerprint()}
    assert len(prints) == 4 and TrailnetSegmenter(rgb_path).fingerprint() in prints


def test_backend_registry_and_labels_backend():
    # the yolo and onnx backends: tests/test_perception_yolo.py
    with pytest.raises(InputError, match=r"segmenter\.model is not set"):
        make_segmenter(SegmenterParams())
    seg = make_segmenter(SegmenterParams(backend="labels"))
    assert isinstance(seg, LabelsSegmenter)
    labels = np.array([[2, 7, 255], [9, 0, 5]], np.uint8)
    intr = CameraIntrinsics(3, 2, np.eye(3))
    frame = RGBDFrame(5, np.zeros((2, 3, 3), np.uint8), np.ones((2, 3), np.float32), intr,
                      labels=labels)
    out = seg.segment_frame(frame)
    assert out.labels.tolist() == [[2, 7, 255], [255, 0, 5]]
    assert out.confidence.tolist() == [[1, 1, 0], [0, 1, 1]]
    bare = RGBDFrame(6, frame.rgb, frame.depth, intr)
    with pytest.raises(InputError, match="no ground-truth label image"):
        seg.segment_frame(bare)
    with pytest.raises(InputError, match="labels"):
        seg.segment(frame.rgb)


def test_cosine_schedule_and_class_weights(tmp_path):
    from trailmap.perception.train import _class_weights

    labs = np.array([0] * 90 + [2] * 10 + [255] * 50, np.uint8)
    w = _class_weights(TrainParams(class_weights="inverse_sqrt"), labs).numpy()
    assert w[2] / w[0] == pytest.approx(3.0)  # sqrt(90 / 10)
    assert w[[0, 2]].mean() == pytest.approx(1.0) and (w[[1, 3, 4, 5, 6, 7]] == 1).all()
    assert _class_weights(TrainParams(), labs) is None

    root = make_colour_export(tmp_path / "export", n_train=4, n_val=0)
    lrs = []
    report = train_segmenter(root, tmp_path / "c.pt", TrainParams(
        epochs=3, schedule="cosine", class_weights="inverse_sqrt", warmup_fraction=0.3,
        batch_size=1, lr=1e-2, input_size=(W, H)),
        progress=lambda e: lrs.append(e.lr) if e.phase == "train" else None)
    assert report.valid is None and len(report.history) == 3
    assert len(lrs) == 12 and lrs[0] < lrs[1] < lrs[2]  # warm-up over 4 of 12 steps ...
    assert lrs[-1] == pytest.approx(1e-4)  # ... then cosine decay to 1 % of lr


def test_class_offsets_undo_a_pull_towards_one_class():
    from trailmap.perception.train import fit_class_bias

    rng = np.random.default_rng(3)
    labels = rng.choice(3, size=40_000, p=[0.6, 0.3, 0.1])
    logits = rng.normal(0.0, 1.0, (3, labels.size)).astype(np.float32)
    logits[labels, np.arange(labels.size)] += 2.0
    fair, _, after_fair = fit_class_bias(logits, labels)
    logits[2] += 1.5  # what a loss weighting class 2 up does to its scores
    bias, before, after = fit_class_bias(logits, labels)
    assert after > before + 0.03  # the pull costs IoU and the offsets win it back ...
    assert after == pytest.approx(after_fair, abs=0.01)
    assert abs(bias.sum()) < 1e-5  # centred: softmax ignores a common offset
    shifted = bias - fair  # ... by moving class 2 down against the others, by about the pull
    assert shifted[2] - shifted[[0, 1]].mean() == pytest.approx(-1.5, abs=0.4)


def test_training_folds_the_fitted_offsets_into_the_classifier(trained, tmp_path):
    root, out, report, _ = trained
    cb = report.class_bias
    assert cb is not None and cb["split"] == "val" and len(cb["offsets"]) == 8
    assert cb["val_miou_after"] >= cb["val_miou_before"]
    raw = torch.load(out, weights_only=True)
    assert raw["metadata"]["class_bias"] == cb
    plain = tmp_path / "plain.pt"
    report2 = train_segmenter(root, plain, TrainParams(epochs=8, class_bias=False, **FAST))
    assert report2.class_bias is None
    bias = torch.load(plain, weights_only=True)["state_dict"]["classifier.bias"]
    # the same seeded training: the two classifiers differ by the offsets alone
    assert torch.allclose(raw["state_dict"]["classifier.bias"] - bias,
                          torch.tensor(cb["offsets"]), atol=1e-5)
