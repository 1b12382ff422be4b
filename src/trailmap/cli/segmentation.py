"""`trailmap train-seg` and `trailmap eval-seg`: the segmentation model."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated

import typer

from trailmap.classes import CLASS_NAMES
from trailmap.cli.common import (
    INPUTS,
    OUTPUTS,
    SETTINGS,
    LabelsTopic,
    Overwrite,
    Recover,
    RgbTopic,
    app,
    check_paths,
    choice_type,
    console,
    field_choices,
    field_default,
    out,
    progress_bar,
    shipped_help,
    topic_overrides,
    user_errors,
)
from trailmap.errors import TrailmapError
from trailmap.perception.params import SegmenterParams, TrainParams

DEFAULT_BACKEND = field_default(SegmenterParams, "backend")


@app.command("train-seg", epilog="Example: trailmap train-seg data/datasets/sim_train "
             "--config trailnet --out trailnet.pt")
@user_errors
def train_seg(
    dataset: Annotated[
        Path, typer.Argument(help="Roboflow / YOLO segmentation export (data.yaml)")
    ],
    out_model: Annotated[Path, typer.Option("--out", "-o", rich_help_panel=OUTPUTS,
                                            help="model checkpoint to write")] = (
        Path("trailnet.pt")
    ),
    overwrite: Overwrite = False,
    epochs: Annotated[int | None, typer.Option(
        min=1, rich_help_panel=SETTINGS,
        help=f"training epochs (default: {field_default(TrainParams, 'epochs')})")] = None,
    batch_size: Annotated[int | None, typer.Option(
        min=1, rich_help_panel=SETTINGS,
        help=f"images per step (default: {field_default(TrainParams, 'batch_size')})")] = None,
    seed: Annotated[int | None, typer.Option(
        rich_help_panel=SETTINGS,
        help=f"seed (default: {field_default(TrainParams, 'seed')})")] = None,
    resume: Annotated[bool, typer.Option(rich_help_panel=SETTINGS,
                                         help="continue from <out>.state.pt")] = False,
    config: Annotated[
        str | None,
        typer.Option(rich_help_panel=SETTINGS,
                     help=shipped_help("train", "training settings (the train: section of a "
                                       "pipeline config)")),
    ] = None,
) -> None:
    """Train the trailnet segmentation network on a YOLO segmentation dataset."""
    from pydantic import ValidationError

    from trailmap.configfile import load_yaml, validation_message
    from trailmap.fileio import check_output
    from trailmap.perception.dataset import find_data_yaml
    from trailmap.perception.metrics import metrics_table
    from trailmap.perception.params import TrainParams
    from trailmap.perception.train import train_segmenter

    if not Path(dataset).exists():
        raise TrailmapError(f"{dataset}: dataset not found (give a YOLO segmentation export "
                            "folder with data.yaml)")
    find_data_yaml(dataset)
    check_paths([out_model], [dataset, config])
    check_output(out_model, "model checkpoint", folder=False, overwrite=overwrite,
                 same_kind=_is_checkpoint)

    from trailmap.resources import resolve

    values = load_yaml(resolve("train", config)).get("train", {}) if config else {}
    values.update(
        {
            k: v
            for k, v in {
                "epochs": epochs,
                "batch_size": batch_size,
                "seed": seed,
                "resume": resume,
            }.items()
            if v is not None
        }
    )
    try:
        params = TrainParams.model_validate(values)
    except ValidationError as exc:
        raise TrailmapError(validation_message(config or "options", exc)) from None
    with progress_bar() as bar:
        task = bar.add_task("loading", total=None)

        def tick(ev) -> None:
            if ev.phase == "load":
                bar.update(task, description="loading images", completed=ev.step, total=ev.steps)
            elif ev.phase == "train":
                loss = f" loss {ev.loss:.3f}" if ev.loss is not None else ""
                bar.update(
                    task,
                    description=f"epoch {ev.epoch}/{ev.epochs}{loss}",
                    completed=(ev.epoch - 1) * ev.steps + ev.step,
                    total=ev.epochs * ev.steps,
                )
            elif ev.phase == "val" and ev.metrics is not None:
                bar.console.print(f"epoch {ev.epoch}: val mIoU {ev.metrics.miou:.3f}")

        report = train_segmenter(dataset, out_model, params, tick)
    if report.class_bias is not None:
        cb = report.class_bias
        offsets = " ".join(f"{n} {v:+.2f}" for n, v in zip(CLASS_NAMES, cb["offsets"],
                                                            strict=True))
        out.print(f"class offsets fitted on the {cb['split']} split (mIoU at the input size "
                  f"{100 * cb['val_miou_before']:.1f} -> {100 * cb['val_miou_after']:.1f} %): "
                  f"{offsets}")
    for name, metrics in (("valid", report.valid), ("test", report.test)):
        if metrics is not None:
            out.print(metrics_table(metrics, title=f"{name} split"))
    out.print(f"{report.num_params:,} parameters; model written to {report.model_path}")


def _is_checkpoint(path: Path) -> bool:
    """A torch checkpoint file (zip archive) — what train-seg may replace with --overwrite."""
    import zipfile

    return zipfile.is_zipfile(path)


@app.command("eval-seg", epilog="Example: trailmap eval-seg data/samples/heldout --split all "
             "--json metrics.json")
@user_errors
def eval_seg(
    data: Annotated[
        Path,
        typer.Argument(
            help="a YOLO segmentation dataset folder, or a recording with a labels topic"
        ),
    ],
    model: Annotated[
        Path | None,
        typer.Option(rich_help_panel=SETTINGS, help="model: trailnet .pt, YOLO .pt or .onnx "
                     "(default: the shipped trailnet)"),
    ] = None,
    backend: Annotated[choice_type(field_choices(SegmenterParams, "backend")),
                       typer.Option(rich_help_panel=SETTINGS, help="segmenter backend")] = (
        DEFAULT_BACKEND),
    split: Annotated[str, typer.Option(rich_help_panel=INPUTS,
                                       help="dataset split: train | val | test | all")] = "test",
    every: Annotated[int, typer.Option(min=1, rich_help_panel=INPUTS,
                                       help="recordings: every n-th RGB frame")] = 5,
    recover: Recover = False,
    rgb_topic: RgbTopic = None,
    labels_topic: LabelsTopic = None,
    json_out: Annotated[Path | None, typer.Option("--json", rich_help_panel=OUTPUTS,
                                                  help="also write the metrics as JSON")] = None,
    overwrite: Overwrite = False,
) -> None:
    """Per-class IoU, mIoU and pixel accuracy of a segmenter on labelled data.

    A class with too few labelled pixels to judge is marked scarce (its IoU rests on a few
    objects, or with none on false positives alone; the table's note gives the share) and a
    second mIoU leaves such classes out.
    """
    from trailmap.fileio import check_output, place_output, write_json
    from trailmap.io import open_log

    if not data.exists():
        raise TrailmapError(f"{data}: not found (give a YOLO segmentation export folder or a "
                            "recording with a labels topic)")
    if backend == "labels":
        raise TrailmapError("--backend labels: eval-seg would compare the label images with "
                            "themselves; evaluate trailnet, yolo or onnx")
    if json_out is not None:
        check_paths([json_out], [data, model])
        check_output(json_out, "metrics file", folder=False, overwrite=overwrite,
                     same_kind=_is_metrics_json, option="--json")
    from trailmap.config import load_config
    from trailmap.perception.dataset import is_export
    from trailmap.perception.metrics import (
        evaluate_dataset,
        evaluate_segmenter,
        labelled_frames,
        metrics_table,
    )
    from trailmap.perception.segmenter import make_segmenter

    cfg = load_config().with_options(segmenter__backend=backend, segmenter__model=model)
    model = cfg.segmenter.model
    reader = None if is_export(data) else open_log(data, recover=recover)
    segmenter = make_segmenter(cfg.segmenter)
    with progress_bar() as bar:
        task = bar.add_task("segmenting", total=None)

        def tick(*args) -> None:
            bar.update(task, advance=1)

        if is_export(data):
            metrics = evaluate_dataset(segmenter, data, split, progress=tick)
            title = f"{data} [{split}]"
        else:
            with reader:
                metrics = evaluate_segmenter(
                    segmenter,
                    labelled_frames(reader, every,
                                    topic_overrides(rgb=rgb_topic, labels=labels_topic)),
                    progress=tick,
                )
            title = str(data)
    out.print(metrics_table(metrics, title=title))
    for line in reader.report.lines() if reader is not None else ():
        console.print(f"[yellow]note:[/] {line}", highlight=False)
    if json_out:
        staged = json_out.with_name(f".{json_out.name}.{os.getpid()}.partial")
        try:
            write_json(staged, {"data": str(data), "split": split, "model": str(model),
                                "backend": backend, **metrics.as_dict()})
            place_output(staged, json_out, "metrics file")
        finally:
            staged.unlink(missing_ok=True)
        out.print(f"metrics written to {json_out}")


def _is_metrics_json(path: Path) -> bool:
    """An eval-seg metrics file (JSON with mIoU) — what --overwrite may replace."""

    try:
        return "miou" in json.loads(path.read_text())
    except (OSError, ValueError, TypeError):
        return False
