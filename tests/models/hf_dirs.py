"""A small transformers SegFormer saved as ``save_pretrained`` does, for the model tests."""

from __future__ import annotations

from pathlib import Path

import torch

LABELS = {0: "wall", 1: "floor", 2: "sky", 3: "road"}
PROC_MEAN, PROC_STD = [0.5, 0.4, 0.3], [0.2, 0.25, 0.3]


def segformer_dir(folder: Path, *, processor: bool = True) -> Path:
    """A SegFormer that is not b0 (hidden sizes 16/32/64/128), saved as transformers does."""
    from transformers import (
        SegformerConfig,
        SegformerForSemanticSegmentation,
        SegformerImageProcessor,
    )

    config = SegformerConfig(
        hidden_sizes=[16, 32, 64, 128],
        depths=[1, 1, 1, 1],
        decoder_hidden_size=32,
        num_attention_heads=[1, 1, 2, 2],
        num_labels=4,
        id2label=LABELS,
        label2id={v: k for k, v in LABELS.items()},
    )
    torch.manual_seed(0)
    SegformerForSemanticSegmentation(config).save_pretrained(folder)
    if processor:
        SegformerImageProcessor(image_mean=PROC_MEAN, image_std=PROC_STD).save_pretrained(folder)
    return folder
