"""`trailmap train-seg` and `trailmap eval-seg`: the segmentation model."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from trailmap.cli.common import (
    LabelsTopic,
    RgbTopic,
    app,
    out,
    progress_bar,
    topic_overrides,
    user_errors,
)
from trailmap.errors import TrailmapError


@app.command("train-seg")
@user_errors
def train_seg(
    dataset: Annotated[
        Path, typer.Argument(help="Roboflow / YOLO segmentation export (data.yaml)")
    ],
    out_model: Annotated[Path, typer.Option("--out", "-o", help="model checkpoint to write")] = (
        Path("trailnet.pt")
    ),
    epochs: Annotated[int | None, typer.Option(min=1, help="training epochs")] = None,
    batch_size: Annotated[int | None, typer.Option(min=1)] = None,
    seed: Annotated[int | None, typer.Option()] = None,
    resume: Annotated[bool, typer.Option(help="continue from <out>.state.pt")] = False,
    config: Annotated[
        Path | None,
        typer.Option(
            help="YAML with training settings (the `train:` keys of configs/default.yaml)"
        ),
    ] = None,
) -> None:
    """Train the trailnet segmentation network on a YOLO segmentation dataset."""
    from pydantic import ValidationError

    from trailmap.configfile import load_yaml, validation_message
    from trailmap.perception.metrics import metrics_table
    from trailmap.perception.params import TrainParams
    from trailmap.perception.train import train_segmenter

    values = load_yaml(config).get("train", {}) if config else {}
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
    for name, metrics in (("valid", report.valid), ("test", report.test)):
        if metrics is not None:
            out.print(metrics_table(metrics, title=f"{name} split"))
    out.print(f"{report.num_params:,} parameters; model written to {report.model_path}")


@app.command("eval-seg")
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
        typer.Option(help="model: trailnet .pt, YOLO .pt or .onnx (default: the shipped trailnet)"),
    ] = None,
    backend: Annotated[str, typer.Option(help="trailnet | labels | yolo | onnx")] = "trailnet",
    split: Annotated[str, typer.Option(help="dataset split: train | val | test | all")] = "test",
    every: Annotated[int, typer.Option(min=1, help="recordings: every n-th RGB frame")] = 5,
    rgb_topic: RgbTopic = None,
    labels_topic: LabelsTopic = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="also write metrics")] = None,
) -> None:
    """Per-class IoU, mIoU and pixel accuracy of a segmenter on labelled data."""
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
    segmenter = make_segmenter(cfg.segmenter)
    with progress_bar() as bar:
        task = bar.add_task("segmenting", total=None)

        def tick(*args) -> None:
            bar.update(task, advance=1)

        if is_export(data):
            metrics = evaluate_dataset(segmenter, data, split, progress=tick)
            title = f"{data} [{split}]"
        else:
            metrics = evaluate_segmenter(
                segmenter,
                labelled_frames(data, every, topic_overrides(rgb=rgb_topic, labels=labels_topic)),
                progress=tick,
            )
            title = str(data)
    out.print(metrics_table(metrics, title=title))
    if json_out:
        json_out.write_text(
            json.dumps(
                {
                    "data": str(data),
                    "split": split,
                    "model": str(model),
                    "backend": backend,
                    **metrics.as_dict(),
                },
                indent=1,
            )
        )
        out.print(f"metrics written to {json_out}")
