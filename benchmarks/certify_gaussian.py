"""What the ``gaussian`` defense does: ``none`` and ``gaussian`` trained alike, then scored
clean, under Gaussian noise and certified.

Both start from the same tiny SegFormer (seed 0) and train with the same configuration on
``synthetic-indoor``; ``gaussian`` adds ``N(0, sigma^2)`` in pixel space. The table gives
each model's clean mIoU, its mIoU and pixel accuracy on noisy copies of the test images
(one seeded draw of the same sigma per image), and SegCertify's certified mIoU, abstain
rate and certified obstacle-as-free rate at each radius (sigma as trained).

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/certify_gaussian.py
    .venv/bin/python benchmarks/certify_gaussian.py --epochs 8 --train-items 128 --n 1000
"""

from __future__ import annotations

import argparse
import os
import tempfile
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch

from robustseg import DATASETS, DEFENSES
from robustseg.certify import certified_scores, certify
from robustseg.engine import TrainConfig, build_model, train
from robustseg.metrics import confusion_matrix, scores_from_confusion
from robustseg.models import unchecked_inputs
from robustseg.seeding import RandomSource


def _trained(defense: Any, args: argparse.Namespace, folder: str) -> torch.nn.Module:
    data = DATASETS.create(
        "synthetic-indoor", split="train", image_size=args.size, num_items=args.train_items
    )
    model = build_model("segformer", variant="tiny", num_classes=data.num_classes, seed=0)
    config = TrainConfig(epochs=args.epochs, batch_size=8, device="cpu", lr=args.lr, seed=0)
    return train(model, defense, data, config=config, out_dir=folder).model.eval()


def _noisy_scores(
    model: torch.nn.Module, images: torch.Tensor, labels: torch.Tensor, sigma: float
) -> Any:
    noise = RandomSource(7, list(range(len(images))), "cpu").normal_(torch.empty_like(images))
    with torch.no_grad(), unchecked_inputs(model):
        pred = model(images + sigma * noise).argmax(dim=1)
    return scores_from_confusion(confusion_matrix(pred, labels, 2), free_class=1)


def _row(name: str, model: torch.nn.Module, test: Any, args: argparse.Namespace) -> list[str]:
    images = torch.stack([test[i][0] for i in range(len(test))])
    labels = torch.stack([test[i][1] for i in range(len(test))])
    with torch.no_grad():
        clean = scores_from_confusion(confusion_matrix(model(images), labels, 2), free_class=1)
    noisy = _noisy_scores(model, images, labels, args.sigma)
    result = certify(model, images, sigma=args.sigma, n0=args.n0, n=args.n, alpha=0.001,
                     radius=args.radii, sample_ids=list(range(len(images))))  # fmt: skip
    counts = result.confusion(labels).sum(dim=1)
    smoothed = result.smoothed_confusion(labels).sum(dim=0)
    cells = [name, f"{clean.miou:.3f}", f"{noisy.miou:.3f}", f"{noisy.pixel_accuracy:.3f}"]
    for radius, matrix in zip(args.radii, counts, strict=True):
        s = certified_scores(matrix, radius=radius, smoothed=smoothed, free_class=1)
        cells.append(
            f"{s.certified_miou:.3f} / {s.abstain_rate:.3f} / {s.certified_obstacle_as_free:.4f}"
        )
    return cells


def main() -> None:
    """Train both, score both, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--sigma", type=float, default=0.25)
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--train-items", type=int, default=64)
    parser.add_argument("--test-items", type=int, default=16)
    parser.add_argument("--lr", type=float, default=0.01)
    parser.add_argument("--n0", type=int, default=10)
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--radii", type=float, nargs="+", default=[0.0, 0.12])
    args = parser.parse_args()
    test = DATASETS.create(
        "synthetic-indoor", split="test", image_size=args.size, num_items=args.test_items
    )
    radii = " | ".join(f"R={r:g}: cert. mIoU / abstain / obst.-as-free" for r in args.radii)
    print(f"sigma {args.sigma}, {args.size} px, {args.train_items} training images x "
          f"{args.epochs} epochs, {args.test_items} test images, n0 {args.n0}, n {args.n}, "
          "alpha 0.001")  # fmt: skip
    print(f"| defense | clean mIoU | noisy mIoU | noisy pixel acc. | {radii} |")
    print("|---" * (4 + len(args.radii)) + "|")
    with tempfile.TemporaryDirectory() as folder:
        for name, defense in (
            ("none", DEFENSES.create("none")),
            (f"gaussian (sigma {args.sigma:g})", DEFENSES.create("gaussian", sigma=args.sigma)),
        ):
            model = _trained(defense, args, os.path.join(folder, name.split()[0]))
            print("| " + " | ".join(_row(name, model, test, args)) + " |", flush=True)


if __name__ == "__main__":
    main()
