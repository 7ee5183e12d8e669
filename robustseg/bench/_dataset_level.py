"""An attack with several runs (``sea``) evaluated once for both of its worst cases.

:class:`RunsAttack` stands in for such an attack in :func:`~robustseg.engine.evaluate`:
each call runs the attack's ``runs`` once, scores every run's adversarial images, keeps
the per-run per-image confusion matrices and returns, per image, the run with the lowest
per-image mIoU (``per_image_worst``: the per-image worst case, what the attack itself
returns). From the kept
matrices :func:`dataset_level` computes SEA's dataset-level worst case without attacking
again.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from robustseg.attacks.sea_selection import dataset_level_worst, per_image_worst
from robustseg.engine import distributed as _dist
from robustseg.metrics import per_image_confusion, predicted_labels, scores_from_confusion

__all__ = ["RunsAttack", "dataset_level", "has_runs"]

#: Greedy rounds of the dataset-level selection.
ROUNDS = 3


def has_runs(attack: Any) -> bool:
    """Whether ``attack`` is an untargeted attack exposing its runs
    (``runs(model, images, labels, sample_ids=)``); a targeted one picks its runs by the
    target, not by mIoU, and has no dataset-level worst case."""
    return callable(getattr(attack, "runs", None)) and not getattr(attack, "targeted", False)


class RunsAttack:
    """An attack with ``runs``, called as an attack, that keeps what every run did.

    Args:
        attack: the attack (``runs(model, images, labels, *, sample_ids)`` returns a dict
            of run name -> adversarial images).
        num_classes: the dataset's number of classes.
        ignore_index: the dataset's ignore index.
    """

    def __init__(self, attack: Any, num_classes: int, ignore_index: int) -> None:
        self.attack = attack
        self.name = getattr(attack, "name", "")
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.names: list[str] = []
        # sample id -> [R, C, C]; a micro-batch retried after running out of memory
        # overwrites its first entries instead of adding to them.
        self._per_image: dict[int, Tensor] = {}

    def describe(self) -> dict[str, Any]:
        """The wrapped attack's description."""
        return dict(self.attack.describe())

    def __call__(
        self,
        model: nn.Module,
        images: Tensor,
        labels: Tensor,
        *,
        sample_ids: Sequence[int] | None = None,
    ) -> Tensor:
        """Run every run once; keep their per-image matrices; return the per-image worst."""
        runs = self.attack.runs(model, images, labels, sample_ids=sample_ids)
        self.names = list(runs)
        stacked = torch.stack([runs[name] for name in self.names])  # [R, B, 3, H, W]
        with torch.no_grad():
            matrices = torch.stack(
                [
                    per_image_confusion(
                        predicted_labels(model(adv)), labels, self.num_classes, self.ignore_index
                    )
                    for adv in stacked
                ]
            )  # [R, B, C, C]
        pick = per_image_worst(matrices).to(stacked.device)
        ids = list(range(images.shape[0])) if sample_ids is None else list(sample_ids)
        for column, sample in enumerate(ids):
            self._per_image[int(sample)] = matrices[:, column].cpu()
        return stacked[pick, torch.arange(images.shape[0], device=pick.device)].detach()

    def per_run(self) -> Tensor:
        """The kept matrices ``[R, N, C, C]``, images by sample id (every rank's)."""
        kept = self._per_image
        if _dist.is_distributed():
            shards: list[Any] = [None] * _dist.world_size()
            torch.distributed.all_gather_object(shards, kept)
            kept = {k: v for shard in shards for k, v in shard.items()}
        return torch.stack([kept[k] for k in sorted(kept)], dim=1)


def dataset_level(
    per_run: Tensor, names: Sequence[str], class_names: Sequence[str], free_class: int | None
) -> dict[str, Any]:
    """SEA's dataset-level worst case of per-run per-image matrices ``[R, N, C, C]``.

    Per image, the run chosen by the greedy selection (``dataset_level_worst``, a few
    rounds) that lowers the dataset mIoU most; the mIoU of the chosen predictions (never
    above the per-image worst case's).

    Returns:
        ``{"miou": float, "runs": [names], "chosen": {name: count}}`` (the cell record's
        ``dataset_level``).
    """
    chosen = dataset_level_worst(per_run, rounds=ROUNDS).long().cpu()
    picked = per_run[chosen, torch.arange(per_run.shape[1])]
    miou = scores_from_confusion(picked.sum(dim=0), class_names, free_class).miou
    counts = torch.bincount(chosen, minlength=len(names)).tolist()
    return {
        "miou": float(miou),
        "runs": list(names),
        "chosen": {name: int(n) for name, n in zip(names, counts, strict=True)},
    }
