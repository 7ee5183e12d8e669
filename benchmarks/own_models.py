"""Bring your own model, end to end: models written by plain library code, evaluated as they are
at their data's native resolution, then fine-tuned from with ``at`` and ``hidden-at``.

This is what a team arriving with its own models does, done with code that does not use
robustseg at all to make the models and the data:

1. an indoor free-space folder (``freespace-folder`` layout: ``<scene>/positive`` is the
   training split, ``<scene>/challenging`` the test split, labels 0 / 255) whose images have
   two native sizes (``--sizes``, default 120x160 and 144x192), rendered from robustseg's
   synthetic indoor scenes but written as ordinary PNG files;
2. a transformers SegFormer directory (not B0's architecture: hidden sizes 16/32/64/128,
   ADE20K-like classes ``wall``, ``floor``, ``person``, ``road``, a
   ``preprocessor_config.json`` with its own mean/std) and an smp DeepLabV3 (ResNet-18)
   ``state_dict`` saved with ``torch.save``, each trained for ``--steps`` steps by a plain
   PyTorch loop on the training images (so they are models, not noise);
3. ``robustseg bench`` on a config that names them (``transformers`` with
   ``class_map = ["*", ["floor", "road"]]``, ``deeplabv3`` with ``weights =``), with the
   defenses ``as-is``, ``at`` and ``hidden-at`` (fine-tuned from the given weights), at
   ``image_size = "native"``, a validation split carved from the training split, PGD-5 at eps 0.01.

It prints the bench's matrices (``robustseg show``) and the wall time of each step.

Usage::

    .venv/bin/python benchmarks/own_models.py --out robustseg-runs/own-models
    .venv/bin/python benchmarks/own_models.py --out /tmp/own --steps 20 --images 8 --epochs 1
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

ADE_LIKE = {0: "wall", 1: "floor", 2: "person", 3: "road"}


def write_indoor_folder(root: Path, sizes: list[tuple[int, int]], images: int, seed: int) -> None:
    """``images`` training and test scenes per size, as PNG files in the freespace layout."""
    from robustseg import DATASETS

    for split, folder in (("train", "positive"), ("test", "challenging")):
        (root / "lab" / folder / "images").mkdir(parents=True, exist_ok=True)
        (root / "lab" / folder / "labels").mkdir(parents=True, exist_ok=True)
        for size_index, size in enumerate(sizes):
            scenes = DATASETS.create(
                "synthetic-indoor",
                split=split,
                image_size=size,
                num_items=images,
                seed=seed + size_index,
            )
            for i in range(len(scenes)):
                image, mask = scenes[i]
                rgb = (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                label = np.where(mask.numpy() == 1, 255, 0).astype(np.uint8)
                name = f"{size_index}_{i:04d}.png"
                Image.fromarray(rgb).save(root / "lab" / folder / "images" / name)
                Image.fromarray(label).save(root / "lab" / folder / "labels" / name)


def _training_batches(root: Path, batch: int = 8) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The training images as batches (images [B,3,H,W] in [0,1], 0/1 masks [B,H,W]) of
    one size each."""
    by_size: dict[tuple[int, int], list[tuple[np.ndarray, np.ndarray]]] = {}
    folder = root / "lab" / "positive"
    for path in sorted((folder / "images").glob("*.png")):
        rgb = np.asarray(Image.open(path), dtype=np.float32) / 255
        label = (np.asarray(Image.open(folder / "labels" / path.name)) > 127).astype(np.int64)
        by_size.setdefault(label.shape, []).append((rgb, label))
    return [
        (
            torch.from_numpy(np.stack([r for r, _ in items[i : i + batch]])).permute(0, 3, 1, 2),
            torch.from_numpy(np.stack([m for _, m in items[i : i + batch]])),
        )
        for items in by_size.values()
        for i in range(0, len(items), batch)
    ]


def _fit(net: torch.nn.Module, logits_of, batches, steps: int, lr: float) -> float:  # type: ignore[no-untyped-def]
    """A plain training loop (AdamW, CE); returns the last loss."""
    optimiser = torch.optim.AdamW(net.parameters(), lr=lr)
    net.train()
    loss = torch.tensor(float("nan"))
    for step in range(steps):
        images, masks = batches[step % len(batches)]
        loss = F.cross_entropy(logits_of(images, masks.shape[-2:]), masks)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return float(loss.detach())


def write_segformer_directory(folder: Path, batches, steps: int) -> float:  # type: ignore[no-untyped-def]
    """A SegFormer with ADE20K-like classes trained by plain transformers code, saved as a
    directory; the free pixels are taught as ``floor``, the others as ``wall``."""
    from transformers import (
        SegformerConfig,
        SegformerForSemanticSegmentation,
        SegformerImageProcessor,
    )

    config = SegformerConfig(
        hidden_sizes=[16, 32, 64, 128],
        depths=[1, 1, 1, 1],
        decoder_hidden_size=64,
        num_attention_heads=[1, 1, 2, 2],
        num_labels=len(ADE_LIKE),
        id2label=ADE_LIKE,
        label2id={v: k for k, v in ADE_LIKE.items()},
    )
    torch.manual_seed(0)
    net = SegformerForSemanticSegmentation(config)
    mean, std = torch.tensor([0.45, 0.45, 0.4]), torch.tensor([0.25, 0.25, 0.25])

    def logits_of(images: torch.Tensor, size: torch.Size) -> torch.Tensor:
        x = (images - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1)
        return F.interpolate(net(pixel_values=x).logits, size=size, mode="bilinear")

    # Class 1 is "floor": the free-space masks (0 wall / 1 floor) are already its indices.
    loss = _fit(net, logits_of, batches, steps, lr=1e-3)
    net.save_pretrained(folder)
    SegformerImageProcessor(image_mean=mean.tolist(), image_std=std.tolist()).save_pretrained(
        folder
    )
    return loss


def write_smp_state_dict(path: Path, batches, steps: int) -> float:  # type: ignore[no-untyped-def]
    """An smp DeepLabV3 (ResNet-18) trained by a plain loop; its state_dict via torch.save.

    Normalised with ImageNet's mean/std, as robustseg's smp entries expect by default.
    """
    import segmentation_models_pytorch as smp

    torch.manual_seed(0)
    net = smp.DeepLabV3("resnet18", encoder_weights=None, classes=2)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)

    def logits_of(images: torch.Tensor, size: torch.Size) -> torch.Tensor:
        return F.interpolate(net((images - mean) / std), size=size, mode="bilinear")

    loss = _fit(net, logits_of, batches, steps, lr=1e-3)
    torch.save(net.state_dict(), path)
    return loss


def bench_config(out: Path, args: argparse.Namespace) -> str:
    """The bench config naming the two models (TOML)."""
    return f"""\
out = "{out / "bench"}"
dataset = "freespace-folder"
data_root = "{out / "data"}"
image_size = "native"
val_fraction = 0.25
epochs = {args.epochs}
eps = [0, 0.01]
eval_batch_size = 8
seed = 0

[train]
batch_size = 4
lr = 0.001
optimizer = "adamw"
patience = 2

[[models]]
name = "transformers"
label = "their-segformer"
args = {{ source = "{out / "their-segformer"}", class_map = ["*", ["floor", "road"]] }}

[[models]]
name = "deeplabv3"
label = "their-deeplabv3"
args = {{ weights = "{out / "their-deeplabv3.pt"}" }}

[[defenses]]
name = "as-is"

[[defenses]]
name = "at"

[[defenses]]
name = "hidden-at"

[[attacks]]
name = "pgd"
args = {{ steps = 5 }}
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="robustseg-runs/own-models")
    parser.add_argument("--sizes", default="120x160,144x192", help="native sizes HxW")
    parser.add_argument("--images", type=int, default=12, help="images per split and size")
    parser.add_argument("--steps", type=int, default=60, help="plain training steps per model")
    parser.add_argument("--epochs", type=int, default=3, help="fine-tuning epochs (at, hidden-at)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    out = Path(args.out).resolve()
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    seconds: dict[str, float] = {}

    t0 = time.perf_counter()
    write_indoor_folder(out / "data", sizes, args.images, args.seed)  # type: ignore[arg-type]
    batches = _training_batches(out / "data")
    seconds["data"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    seg_loss = write_segformer_directory(out / "their-segformer", batches, args.steps)
    smp_loss = write_smp_state_dict(out / "their-deeplabv3.pt", batches, args.steps)
    seconds["their training"] = time.perf_counter() - t0
    print(f"their models: SegFormer final CE {seg_loss:.3f}, DeepLabV3 final CE {smp_loss:.3f}")

    config = out / "bench.toml"
    config.write_text(bench_config(out, args))
    t0 = time.perf_counter()
    command = [sys.executable, "-m", "robustseg", "bench", str(config), "--no-progress"]
    subprocess.run(command, check=True)
    seconds["robustseg bench"] = time.perf_counter() - t0
    subprocess.run([sys.executable, "-m", "robustseg", "show", str(out / "bench")], check=True)
    print("seconds:", json.dumps({k: round(v, 1) for k, v in seconds.items()}))


if __name__ == "__main__":
    main()
