"""The fitted cells of the bench: a universal perturbation or a patch, fitted once per cell.

A fitted attack (``universal``, ``patch``) is fitted on the bench's training split (in
order, in batches of ``eval_batch_size``, with the augmentation of the first epoch if the
split augments, seeded with the bench's seed; the model in eval mode) and then applied to
the test split. Its state is saved next to the cell, before the
cell itself, so an interrupted run loads it instead of fitting again::

    cache/cells/<cell-hash>.fitted.safetensors   the learnt state (FittedAttack.save)
    cache/cells/<cell-hash>.fitted.json          its sidecar: describe(), the fit, digest
    cache/cells/<cell-hash>.patch.png            a patch as printed (Patch.save_patch)
    cache/cells/<cell-hash>.scenes.png           the first test scenes with the patch placed
    cache/cells/<cell-hash>.universal.png        a universal perturbation, amplified
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from torch import nn

from robustseg._atomic import atomic_write
from robustseg._digest import Verdict, warn_once
from robustseg.attacks.fitted_files import state_verdict
from robustseg.bench.grid import PreparedGrid
from robustseg.errors import ConfigError
from robustseg.rundir.store import BenchStore

__all__ = ["SCENES", "fit_or_load", "save_patch_images", "saved_state_intact"]

logger = logging.getLogger(__name__)


#: How many test scenes the scenes image shows.
SCENES = 4


def fit_or_load(
    prep: PreparedGrid,
    store: BenchStore,
    model: nn.Module,
    attack: Any,
    cell_hash: str,
    *,
    save: bool,
) -> bool:
    """Load the cell's saved state into ``attack``, or fit it on the training split.

    Args:
        prep: the prepared grid (its training split and batch size).
        store: the bench directory's cache.
        model: the trained model.
        attack: the unfitted attack of the cell.
        cell_hash: the cell's key.
        save: write the fitted state (the main rank).

    Returns:
        Whether it was fitted (``False``: loaded).
    """
    path = store.fitted_path(cell_hash)
    if saved_state_intact(store.root, path):
        attack.load(path)
        return False
    # The augmentation (if any) of the first epoch, whatever epoch a training left it at:
    # the fit is the same in the process that trained and in one that loaded the model.
    prep.train_set.set_epoch(0)
    attack.fit_on(model, prep.train_set, batch_size=prep.config.eval_batch_size)
    if save:
        path.parent.mkdir(parents=True, exist_ok=True)
        attack.save(path)
    return True


def saved_state_intact(root: Path, path: Path) -> bool:
    """Whether the fitted state cached at ``path`` (and its sidecar) can be loaded: both
    files there and matching their digests. One that cannot is warned about, once."""
    if not (path.is_file() and path.with_suffix(".json").is_file()):
        return False
    try:
        file, verdict = state_verdict(path)
        what = verdict.describe()
    except ConfigError as exc:
        file, verdict, what = path, Verdict.MISMATCH, f"cannot be read ({exc.message})"
    if verdict is not Verdict.INTACT:
        where = file.relative_to(root).as_posix()
        warn_once(logger, file, f"fitted state {where} {what}, so it is fitted again")
    return verdict is Verdict.INTACT


def save_patch_images(prep: PreparedGrid, store: BenchStore, attack: Any, cell_hash: str) -> None:
    """Write the patch PNG and the first :data:`SCENES` test scenes with it placed."""
    from PIL import Image

    attack.save_patch(store.patch_png(cell_hash))  # written atomically
    test_set = prep.test_set
    sizes = test_set.item_sizes()
    indices = [i for i in range(min(SCENES, len(test_set))) if sizes[i] == sizes[0]]
    images = torch.stack([test_set.images[i] for i in indices]).to(prep.device)
    labels = torch.stack([test_set.masks[i] for i in indices]).to(prep.device)
    placed = attack.place(images, labels, seed=prep.config.seed)
    strip = torch.cat(list(placed.cpu().float().clamp(0, 1)), dim=2)  # [3, H, k * W]
    pixels = (strip * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    atomic_write(
        store.scenes_png(cell_hash),
        lambda tmp: Image.fromarray(pixels, mode="RGB").save(tmp, format="PNG"),
    )
