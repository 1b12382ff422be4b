"""trailnet: a compact pure-torch semantic segmentation network and its checkpoint format.

Architecture (about 0.47 M parameters with the default hparams):

- encoder: a stride-2 3x3 stem, then depthwise-separable (DS) stages at 1/4, 1/8 and 1/16 of
  the input; the last stage uses dilated depthwise convolutions;
- context: a light ASPP at 1/16 (1x1 branch, two dilated DS branches, global-pool branch);
- decoder: context upsampled to 1/4, concatenated with projected 1/8 (upsampled) and 1/4 skip
  features, two DS convs, a 1x1 classifier; logits are bilinearly upsampled to the input size.

The network takes a normalised (N, 3, H, W) float tensor in the channel order recorded in the
checkpoint (RGB for everything this project trains) and returns (N, C, H, W) logits. Any H, W
works (each upsampling targets the size of the tensor it joins).

Checkpoint: a plain dict written with ``torch.save`` and readable with
``torch.load(path, weights_only=True)``; see :func:`make_checkpoint` for its keys.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from trailmap.classes import CLASS_NAMES
from trailmap.errors import InputError

ARCHITECTURE = "trailnet"
CHECKPOINT_FORMAT = "trailmap.segmentation-model"
CHECKPOINT_VERSION = 1

# ImageNet statistics on 0..1 pixel values, RGB order.
DEFAULT_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
DEFAULT_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)

DEFAULT_HPARAMS: dict[str, Any] = {
    "num_classes": len(CLASS_NAMES),
    "stem": 24,
    "widths": [48, 96, 192],  # channels at 1/4, 1/8, 1/16
    "depths": [2, 4, 6],  # DS blocks per stage (the first one strides)
    "dilations": [1, 1, 2],  # depthwise dilation of the non-strided blocks per stage
    "aspp": 128,  # ASPP branch / output channels
    "aspp_dilations": [3, 6],
    "skip": 48,  # projected 1/4 and 1/8 skip channels
    "decoder": 96,
    "dropout": 0.1,
}


class ConvBNReLU(nn.Sequential):
    """k x k convolution + batch norm + ReLU."""

    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1,
                 groups: int = 1) -> None:
        pad = dilation * (k - 1) // 2
        super().__init__(
            nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation, groups=groups, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )


class DSConv(nn.Module):
    """Depthwise 3x3 (strided / dilated) + pointwise 1x1, residual when shapes match."""

    def __init__(self, cin: int, cout: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.dw = ConvBNReLU(cin, cin, 3, stride, dilation, groups=cin)
        self.pw = nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout))
        self.residual = stride == 1 and cin == cout
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.pw(self.dw(x))
        if self.residual:
            y = y + x
        return self.act(y)


class LiteASPP(nn.Module):
    """Light atrous spatial pyramid pooling: 1x1, dilated DS branches, global pooling."""

    def __init__(self, cin: int, cout: int, dilations: list[int]) -> None:
        super().__init__()
        self.branches = nn.ModuleList([ConvBNReLU(cin, cout, 1)])
        for d in dilations:
            self.branches.append(DSConv(cin, cout, 1, d))
        self.pool = nn.Sequential(
            nn.AdaptiveAvgPool2d(1), nn.Conv2d(cin, cout, 1, bias=True), nn.ReLU(inplace=True)
        )
        self.project = ConvBNReLU(cout * (len(dilations) + 2), cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = [b(x) for b in self.branches]
        feats.append(self.pool(x).expand(-1, -1, x.shape[2], x.shape[3]))
        return self.project(torch.cat(feats, 1))


class TrailNet(nn.Module):
    """Compact DS-conv encoder, light ASPP, skip decoder at 1/4 (see the module docstring)."""

    def __init__(self, num_classes: int, stem: int, widths: list[int], depths: list[int],
                 dilations: list[int], aspp: int, aspp_dilations: list[int], skip: int,
                 decoder: int, dropout: float) -> None:
        """All hyper-parameters explicit; :func:`build_model` fills in the defaults."""
        super().__init__()
        widths, depths, dilations = list(widths), list(depths), list(dilations)
        aspp_dilations = list(aspp_dilations)
        if not (len(widths) == len(depths) == len(dilations) == 3):
            raise ValueError("trailnet needs exactly three stages (1/4, 1/8, 1/16)")
        self.stem = ConvBNReLU(3, stem, 3, 2)
        stages = []
        cin = stem
        for w, n, d in zip(widths, depths, dilations, strict=True):
            blocks: list[nn.Module] = [DSConv(cin, w, 2)]
            blocks += [DSConv(w, w, 1, d) for _ in range(max(n - 1, 0))]
            stages.append(nn.Sequential(*blocks))
            cin = w
        self.stage4, self.stage8, self.stage16 = stages
        self.aspp = LiteASPP(widths[2], aspp, aspp_dilations)
        self.skip = ConvBNReLU(widths[0], skip, 1)
        self.mid = ConvBNReLU(widths[1], skip, 1)
        self.decode = nn.Sequential(DSConv(aspp + 2 * skip, decoder), DSConv(decoder, decoder))
        self.dropout = nn.Dropout2d(dropout) if dropout > 0 else nn.Identity()
        self.classifier = nn.Conv2d(decoder, num_classes, 1)
        self.num_classes = num_classes
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.classifier.weight, std=0.01)  # start near uniform class scores

    def forward(self, x: torch.Tensor, output_size: tuple[int, int] | None = None
                ) -> torch.Tensor:
        """(N, 3, H, W) normalised image -> (N, num_classes, H', W') logits.

        (H', W') = ``output_size`` (height, width) if given, else the input's (H, W): the 1/4
        logits are upsampled once, bilinearly, straight to it.
        """
        size = tuple(x.shape[2:]) if output_size is None else tuple(output_size)
        f4 = self.stage4(self.stem(x))
        f8 = self.stage8(f4)
        ctx = self.aspp(self.stage16(f8))
        s4 = f4.shape[2:]
        ctx = F.interpolate(ctx, size=s4, mode="bilinear", align_corners=False)
        mid = F.interpolate(self.mid(f8), size=s4, mode="bilinear", align_corners=False)
        y = self.decode(torch.cat([ctx, mid, self.skip(f4)], 1))
        logits = self.classifier(self.dropout(y))
        return F.interpolate(logits, size=size, mode="bilinear", align_corners=False)


def full_hparams(hparams: dict[str, Any] | None = None) -> dict[str, Any]:
    """``DEFAULT_HPARAMS`` updated with ``hparams``: what a checkpoint records."""
    return {**DEFAULT_HPARAMS, **(hparams or {})}


def build_model(architecture: str = ARCHITECTURE, hparams: dict[str, Any] | None = None
                ) -> TrailNet:
    """Build a network by architecture name and hyper-parameters.

    Defaults are filled in here, not in :class:`TrailNet`: missing keys from
    ``DEFAULT_HPARAMS`` (:func:`full_hparams`, as checkpoints record them), and a stage list
    given as None or empty means its default.
    """
    if architecture != ARCHITECTURE:
        raise ValueError(f"unknown architecture {architecture!r}")
    hp = full_hparams(hparams)
    for key in ("widths", "depths", "dilations", "aspp_dilations"):
        hp[key] = list(hp[key] or DEFAULT_HPARAMS[key])
    return TrailNet(**hp)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


@dataclass(frozen=True)
class TrailnetCheckpoint:
    """A loaded model checkpoint: network (eval mode) and its preprocessing contract.

    ``input_size`` is (width, height) in pixels the net was trained at; ``class_ids`` maps output
    channel i to a trailmap class id; ``mean``/``std`` apply to 0..1 pixel values in
    ``channel_order`` ("RGB" or "BGR").
    """

    path: Path
    model: TrailNet
    architecture: str
    hparams: dict[str, Any]
    class_names: tuple[str, ...]
    class_ids: tuple[int, ...]
    input_size: tuple[int, int]
    channel_order: str
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    metadata: dict[str, Any]


def make_checkpoint(model: TrailNet, hparams: dict[str, Any], *, input_size: tuple[int, int],
                    class_names: tuple[str, ...] = CLASS_NAMES,
                    class_ids: tuple[int, ...] | None = None, channel_order: str = "RGB",
                    mean: tuple[float, ...] = DEFAULT_MEAN, std: tuple[float, ...] = DEFAULT_STD,
                    metadata: dict[str, Any] | None = None) -> dict[str, Any]:
    """The checkpoint dict (only tensors and plain Python values: weights_only-loadable);
    ``hparams`` are recorded with the defaults filled in (:func:`full_hparams`)."""
    ids = tuple(range(len(class_names))) if class_ids is None else tuple(class_ids)
    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "architecture": ARCHITECTURE,
        "hparams": _plain(full_hparams(hparams)),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "class_names": [str(n) for n in class_names],
        "class_ids": [int(i) for i in ids],
        "input_size": [int(input_size[0]), int(input_size[1])],
        "channel_order": str(channel_order),
        "mean": [float(m) for m in mean],
        "std": [float(s) for s in std],
        "metadata": _plain(metadata or {}),
    }


def _plain(obj: Any) -> Any:
    """Convert to plain Python containers/scalars (safe for weights_only loading)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if obj is None or type(obj) in (str, int, float, bool):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item") and getattr(obj, "ndim", 0) == 0:  # numpy / torch scalars
        return obj.item()
    for kind in (bool, int, float):  # subclasses of plain types (e.g. IntEnum)
        if isinstance(obj, kind):
            return kind(obj)
    return str(obj)


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to a temp file in the target folder, then ``os.replace`` onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a model is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_checkpoint(ckpt: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write a checkpoint dict atomically, put in place by
    :func:`trailmap.fileio.place_output` (a file that appeared at ``path`` since the command
    checked it is left as it is, and the checkpoint kept beside it)."""
    from trailmap.fileio import place_output

    path = Path(path)
    staged = path.with_name(f".{path.name}.{os.getpid()}.partial")
    try:
        atomic_torch_save(ckpt, staged)
        return place_output(staged, path, "model checkpoint")
    finally:
        staged.unlink(missing_ok=True)


def _looks_like_torch_file(path: Path) -> bool:
    """A torch zip archive or a pickle (protocol >= 2, torch's legacy format), by its bytes."""
    with open(path, "rb") as f:
        head = f.read(4)
    return head.startswith(b"PK\x03\x04") or head[:1] == b"\x80"


def load_checkpoint(path: str | os.PathLike, device: str = "cpu") -> TrailnetCheckpoint:
    """Load a trailnet checkpoint (``weights_only=True``) and rebuild its network in eval mode.

    Raises InputError (one line, naming the file) for a missing, unreadable, foreign or
    mismatching file.
    """
    path = Path(path)
    fix = "train one with `trailmap train-seg` or point segmenter.model at a trailnet checkpoint"
    if not path.is_file():
        raise InputError(f"{path}: model file not found; {fix}")
    if not _looks_like_torch_file(path):
        raise InputError(f"{path}: not a torch checkpoint (neither a zip archive nor a pickle: "
                         f"a damaged file or another kind of file); {fix}")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt zip, pickle refused, truncated file ...
        text = str(exc)
        if "weights only" in text.lower() or "weights_only" in text.lower():
            msg = ("it names code or objects beyond plain weights, which safe loading "
                   "(weights_only=True) refused: nothing in it was run")
        else:
            first = text.strip().splitlines()[0][:100] if text.strip() else ""
            msg = f"{type(exc).__name__}: {first}" if first else type(exc).__name__
        raise InputError(f"{path}: not a readable torch checkpoint ({msg}); {fix}") from None
    if not isinstance(raw, dict) or "state_dict" not in raw:
        raise InputError(f"{path}: not a trailmap segmentation checkpoint (no state_dict); {fix}")
    arch = raw.get("architecture")
    if arch != ARCHITECTURE:
        raise InputError(
            f"{path}: architecture {arch!r} is not supported by the trailnet backend "
            f"(expected {ARCHITECTURE!r}); {fix}"
        )
    hparams = full_hparams(dict(raw.get("hparams") or {}))
    try:
        model = build_model(ARCHITECTURE, hparams)
        model.load_state_dict(raw["state_dict"], strict=True)
    except (RuntimeError, TypeError, ValueError, KeyError) as exc:
        first = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else ""
        raise InputError(
            f"{path}: weights do not match the trailnet architecture ({first}); "
            f"the file was made by another model or version; {fix}"
        ) from None
    model.to(device).eval()
    class_names = tuple(str(n) for n in raw.get("class_names", CLASS_NAMES))
    class_ids = tuple(int(i) for i in raw.get("class_ids", range(len(class_names))))
    if len(class_ids) != hparams["num_classes"] or any(
        not (0 <= i <= 255) for i in class_ids
    ):
        raise InputError(f"{path}: class_ids do not match the model's outputs; {fix}")
    order = str(raw.get("channel_order", "RGB")).upper()
    if order not in ("RGB", "BGR"):
        raise InputError(f"{path}: unknown channel_order {order!r} (expected RGB or BGR); {fix}")
    w, h = (int(v) for v in raw.get("input_size", (320, 192)))
    return TrailnetCheckpoint(
        path=path,
        model=model,
        architecture=ARCHITECTURE,
        hparams=hparams,
        class_names=class_names,
        class_ids=class_ids,
        input_size=(w, h),
        channel_order=order,
        mean=tuple(float(v) for v in raw.get("mean", DEFAULT_MEAN)),  # type: ignore[arg-type]
        std=tuple(float(v) for v in raw.get("std", DEFAULT_STD)),  # type: ignore[arg-type]
        metadata=dict(raw.get("metadata") or {}),
    )


def fold_batchnorm(model: TrailNet) -> TrailNet:
    """An inference copy of ``model`` with every BatchNorm folded into the convolution before it.

    Each conv + BN pair (in :class:`ConvBNReLU` and the pointwise half of :class:`DSConv`)
    becomes one convolution with W' = W * g / sqrt(var + eps) and b' = (b - mean) * g /
    sqrt(var + eps) + beta, the BN replaced by an identity: the same function in eval mode (to
    float32 rounding, ~1e-5 in the logits), one pass over each feature map less. The network's
    structure, parameter names and checkpoint format are untouched (``model`` is not changed;
    the copy is not for training or saving).
    """
    import copy
    import itertools

    folded = copy.deepcopy(model).eval()
    with torch.no_grad():
        for seq in folded.modules():
            if not isinstance(seq, nn.Sequential):
                continue
            names = list(seq._modules)
            for a, b in itertools.pairwise(names):
                conv, bn = seq._modules[a], seq._modules[b]
                if not (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)):
                    continue
                scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
                conv.weight = nn.Parameter(conv.weight * scale.reshape(-1, 1, 1, 1),
                                           requires_grad=False)
                conv.bias = nn.Parameter((bias - bn.running_mean) * scale + bn.bias,
                                         requires_grad=False)
                seq._modules[b] = nn.Identity()
    return folded


def quarter_size(height: int, width: int) -> tuple[int, int]:
    """(height, width) of trailnet's 1/4 features (and logits before the final upsampling) for
    an input of ``height`` x ``width`` pixels: two stride-2, padding-1 3x3 convolutions."""
    return ((height + 1) // 2 + 1) // 2, ((width + 1) // 2 + 1) // 2
