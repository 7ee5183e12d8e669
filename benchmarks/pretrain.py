"""Pretrain a SegFormer on CamVid's 11 classes and save it as a transformers directory.

The paper fine-tunes an ImageNet-pretrained SegFormer; these machines have no network, so
this script makes the pretrained model itself: SegFormer (default B0) trained with
robustseg's own engine (defense ``none``) on CamVid in ``multiclass`` mode, validated on
CamVid's val split after every epoch (the best epoch kept; early stopping only with
``--patience``), then written with transformers'
``save_pretrained`` (config with CamVid's class names as ``id2label``, ``model.safetensors``)
plus a ``preprocessor_config.json`` holding the mean/std it was trained with. The directory
loads with either model entry::

    { name = "segformer", args = { pretrained = "<out>/pretrained" } }
    { name = "transformers", args = { source = "<out>/pretrained" } }

and fine-tuning it to binary free space (2 classes) replaces the 11-class head by a freshly
initialised one (``ignore_mismatched_sizes``); the encoder and decoder keep their weights.
``benchmarks/camvid_finetune.toml`` is that fine-tuning, with each defense.

Output layout: ``<out>/pretrained/`` (the transformers directory) and ``<out>/train/`` (the
training run: checkpoints and ``metrics.jsonl``; a rerun resumes it).

Usage::

    .venv/bin/python benchmarks/pretrain.py                       # b0, 96x128, 30 epochs
    .venv/bin/python benchmarks/pretrain.py --seed 1 --out robustseg-runs/camvid-pretrain-seed1
    .venv/bin/python benchmarks/pretrain.py --image-size 120 160 --epochs 50
    .venv/bin/python benchmarks/pretrain.py --variant tiny --image-size 32 --epochs 1 \\
        --max-train-items 8 --max-val-items 4 --out /tmp/pretrain-smoke

Without CamVid (``--data-root``, default ``../shared/data/camvid``) it prints why and exits
with status 0, writing nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from robustseg import DATASETS, DEFENSES
from robustseg.bench.splits import SubsetDataset
from robustseg.datasets.camvid import CAMVID_CLASSES
from robustseg.engine import TrainConfig, build_model, load_state, train

#: CamVid's classes without ``Unlabelled`` (which becomes the ignore index).
CLASSES = tuple(CAMVID_CLASSES[:11])


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-root", default="../shared/data/camvid")
    parser.add_argument("--out", default="robustseg-runs/camvid-pretrain")
    parser.add_argument("--variant", default="b0", help="SegFormer variant (b0..b5, tiny)")
    parser.add_argument(
        "--image-size", type=int, nargs="+", default=[96, 128], help="H [W] (default 96 128)"
    )
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=0.05)
    parser.add_argument("--weight-decay", type=float, default=5e-4)
    parser.add_argument(
        "--patience",
        type=int,
        default=0,
        help="early-stopping patience in epochs; 0 (the default) trains every epoch and keeps the "
        "best val epoch, since a from-scratch B0's val mIoU swings between epochs early on",
    )
    parser.add_argument("--augment", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--max-train-items", type=int, default=0, help="0 = all")
    parser.add_argument("--max-val-items", type=int, default=0, help="0 = all")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")
    args = parser.parse_args(argv)
    if len(args.image_size) not in (1, 2):
        parser.error(f"--image-size takes H or H W, but got {args.image_size}")
    return args


def _split(args: argparse.Namespace, split: str, limit: int, augment: bool) -> Any:
    size = args.image_size[0] if len(args.image_size) == 1 else tuple(args.image_size)
    data = DATASETS.create(
        "camvid",
        split=split,
        root=args.data_root,
        mode="multiclass",
        image_size=size,
        augment=augment,
        seed=args.seed,
    )
    return SubsetDataset(data, limit) if 0 < limit < len(data) else data


def preprocessor_config(model: Any) -> dict[str, Any]:
    """A SegFormer image processor config whose normalisation equals ``model``'s.

    robustseg pixels are in [0, 1] and normalised with ``(x - mean) / std``; the processor
    rescales 8-bit pixels by 1/255 first, so the same mean/std apply.
    """
    return {
        "image_processor_type": "SegformerImageProcessor",
        "do_resize": False,
        "do_rescale": True,
        "rescale_factor": 1 / 255,
        "do_normalize": True,
        "image_mean": [float(v) for v in model.mean.flatten()],
        "image_std": [float(v) for v in model.std.flatten()],
        "do_reduce_labels": False,
    }


def save_directory(model: Any, directory: Path) -> Path:
    """Write ``model`` (a robustseg SegFormer) as a transformers directory; returns it."""
    net = model.net
    net.config.id2label = dict(enumerate(CLASSES))
    net.config.label2id = {name: i for i, name in enumerate(CLASSES)}
    directory.mkdir(parents=True, exist_ok=True)
    net.save_pretrained(directory, safe_serialization=True)
    text = json.dumps(preprocessor_config(model), indent=2) + "\n"
    (directory / "preprocessor_config.json").write_text(text, encoding="utf-8")
    return directory


def pretrain(args: argparse.Namespace) -> tuple[Any, Path] | None:
    """Train and save; returns ``(model, directory)``, or ``None`` when CamVid is absent."""
    if not (Path(args.data_root) / "train").is_dir():
        print(
            f"pretrain: skipped: CamVid not found at '{args.data_root}' (expected "
            "train/images and train/labels there; pass --data-root)"
        )
        return None
    train_set = _split(args, "train", args.max_train_items, args.augment)
    val_set = _split(args, "val", args.max_val_items, False)
    model = build_model("segformer", variant=args.variant, num_classes=len(CLASSES), seed=args.seed)
    config = TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        patience=args.patience or None,
        seed=args.seed,
        device=args.device,
        progress=False,
    )
    out = Path(args.out)
    print(
        f"pretrain: SegFormer-{args.variant} on CamVid 11 classes, image size "
        f"{args.image_size}, {len(train_set)} train / {len(val_set)} val images, "
        f"up to {args.epochs} epochs (batch {args.batch_size}, SGD lr {args.lr})"
    )
    start = time.perf_counter()
    result = train(
        model,
        DEFENSES.create("none"),
        train_set,
        val_set=val_set,
        config=config,
        out_dir=out / "train",
        progress=False,
    )
    best = result.best_checkpoint
    if best is not None and best.is_file():
        load_state(model, best)
    model = model.cpu().eval()
    directory = save_directory(model, out / "pretrained")
    print(
        f"pretrain: {result.epochs_completed} epochs in {time.perf_counter() - start:.0f} s, "
        f"best epoch {result.best_epoch} (val mIoU {_score(result.best_metric)}); saved "
        f"'{directory}' (save_pretrained + preprocessor_config.json)"
    )
    print(f'pretrain: use it as {{ name = "segformer", args = {{ pretrained = "{directory}" }} }}')
    return model, directory


def _score(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the script; returns the exit status."""
    pretrain(parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
