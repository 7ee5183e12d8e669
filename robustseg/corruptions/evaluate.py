"""mIoU under corruptions: :func:`evaluate_corruptions` and :class:`CorruptionResults`.

Each (corruption, severity) is one :func:`robustseg.engine.evaluate` run whose "attack" is
the corruption: the images of every batch are corrupted before the model sees them, with the
dataset indices as ``sample_ids`` (an image's corruption does not depend on its batch). A
:class:`~robustseg.corruptions.cache.CorruptionCache` shared by the evaluations of several
models corrupts each batch once.
The mean corruption mIoU is the mean over the evaluated (corruption, severity) cells of a
family: the -C benchmarks' mCE-style summary over the 15 common corruptions at severities 1-5
when all of them are evaluated (:attr:`CorruptionResults.complete`), and separately over the
``robot:*`` ones.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from robustseg.corruptions import CORRUPTIONS
from robustseg.corruptions.base import SEVERITIES, Corruption, check_severity
from robustseg.corruptions.cache import CorruptionCache
from robustseg.corruptions.common import COMMON
from robustseg.engine.eval_result import EvalResult
from robustseg.engine.evaluation import evaluate
from robustseg.errors import ConfigError
from robustseg.validation import check_int

__all__ = ["CorruptedImages", "CorruptionResults", "evaluate_corruptions"]


class CorruptedImages:
    """A corruption at one severity in the shape of an attack, for :func:`evaluate`.

    ``corrupted(model, images, labels, sample_ids=...)`` returns the corrupted images (the
    model and the labels are not used).

    Args:
        corruption: the corruption (a :class:`Corruption`, or a plugin's callable of the
            same call shape).
        severity: 1 to 5.
        seed: the seed of its randomness.
        name: its registry name; default its ``name`` attribute.
        cache: where corrupted batches are kept for the next model evaluated on the same
            images (default: none kept).
    """

    def __init__(
        self,
        corruption: Corruption,
        severity: int,
        seed: int = 0,
        *,
        name: str | None = None,
        cache: CorruptionCache | None = None,
    ) -> None:
        self.corruption = corruption
        self.severity = check_severity(severity)
        self.seed = check_int("seed", seed)
        self.corruption_name = name or str(getattr(corruption, "name", type(corruption).__name__))
        self.name = f"{self.corruption_name}@{self.severity}"
        if cache is not None and not isinstance(cache, CorruptionCache):
            raise ConfigError(
                f"Expected argument `cache` to be a CorruptionCache or None, but got {cache!r}"
            )
        self.cache = cache

    def __call__(
        self,
        model: nn.Module,
        images: Tensor,
        labels: Tensor,
        *,
        sample_ids: Sequence[int] | Tensor | None = None,
    ) -> Tensor:
        """The corrupted ``images`` (see :meth:`Corruption.__call__`)."""

        def corrupt() -> Tensor:
            return self.corruption(images, self.severity, seed=self.seed, sample_ids=sample_ids)

        if self.cache is None:
            return corrupt()
        kind = type(self.corruption)
        identity = {"type": f"{kind.__module__}.{kind.__qualname__}", **self.describe()}
        return self.cache.get_or_corrupt(
            identity, self.severity, self.seed, images, sample_ids, corrupt
        )

    def describe(self) -> dict[str, Any]:
        """The corruption's description with its severity and seed."""
        describe = getattr(self.corruption, "describe", None)
        base = describe() if callable(describe) else {"name": self.corruption_name}
        return {**base, "severity": self.severity, "seed": self.seed}


@dataclass
class CorruptionResults:
    """Scores of one model under corruptions.

    Attributes:
        clean: the clean evaluation.
        results: ``results[name][severity]`` is the evaluation under that corruption.
        families: the family of each evaluated corruption: ``"common"``, ``"robot"``, or a
            plugin's ``family`` attribute (``"other"`` without one).
    """

    clean: EvalResult
    results: dict[str, dict[int, EvalResult]] = field(default_factory=dict)
    families: dict[str, str] = field(default_factory=dict)

    def miou(self, name: str, severity: int) -> float:
        """mIoU under ``name`` at ``severity``.

        Raises:
            ConfigError: that cell was not evaluated.
        """
        if name not in self.results or severity not in self.results[name]:
            raise ConfigError(
                f"Expected an evaluated corruption and severity, but got {name!r} at {severity!r}",
                hint=f"evaluated: {', '.join(sorted(self.results)) or '(none)'}",
            )
        return self.results[name][severity].miou

    def mean_miou(self, family: str = "common") -> float:
        """Mean mIoU over every evaluated (corruption, severity) of ``family`` (NaN if none)."""
        values = [
            result.miou
            for name, by_severity in self.results.items()
            if self.families[name] == family
            for result in by_severity.values()
        ]
        return sum(values) / len(values) if values else math.nan

    @property
    def mean_corruption_miou(self) -> float:
        """Mean mIoU over the evaluated common corruptions and severities."""
        return self.mean_miou("common")

    @property
    def complete(self) -> bool:
        """Whether all 15 common corruptions were evaluated at severities 1-5."""
        return all(set(self.results.get(name, {})) >= set(SEVERITIES) for name in COMMON)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly summary: mIoU per corruption and severity, and the means."""
        return {
            "clean_miou": self.clean.miou,
            "miou": {
                name: {str(s): r.miou for s, r in sorted(by_severity.items())}
                for name, by_severity in self.results.items()
            },
            "families": dict(self.families),
            "mean_corruption_miou": self.mean_corruption_miou,
            "mean_robot_miou": self.mean_miou("robot"),
            "complete": self.complete,
        }


def _corruptions(names: Sequence[str]) -> list[Corruption]:
    if isinstance(names, str) or not names:
        raise ConfigError(
            "Expected argument `names` to be a non-empty list of corruption names, "
            f"but got {names!r}"
        )
    return [CORRUPTIONS.create(name) for name in names]


def evaluate_corruptions(
    model: nn.Module,
    dataset: Dataset[Any],
    names: Sequence[str] = COMMON,
    severities: Sequence[int] = SEVERITIES,
    *,
    batch_size: int = 8,
    device: str | torch.device = "auto",
    seed: int = 0,
    limit: int | None = None,
    progress: bool = False,
    cache: CorruptionCache | None = None,
) -> CorruptionResults:
    """Evaluate ``model`` on ``dataset`` clean and under every corruption at every severity.

    Args:
        model: a SegModel.
        dataset: a SegDataset.
        names: corruption names (``CORRUPTIONS.list()``); default the 15 common ones.
        severities: severities from 1 to 5; default all five.
        batch_size: images per batch.
        device: ``"auto"``, ``"cpu"``, ``"cuda"``, ...
        seed: the corruptions' seed.
        limit: evaluate only the first ``limit`` items.
        progress: show a progress bar per evaluation.
        cache: shared by several models' calls on the same data, each batch corrupted once.

    Returns:
        The :class:`CorruptionResults`.

    Raises:
        UnknownNameError: an unknown corruption name (with the closest names).
        ConfigError: no names, a severity outside 1..5, or a bad evaluation argument.
        MissingDependencyError: imagecorruptions or kornia is not installed.
    """
    corruptions = _corruptions(names)
    checked = [check_severity(s) for s in severities]
    if not checked:
        raise ConfigError(
            "Expected argument `severities` to list at least one of 1..5, but got none"
        )
    options: dict[str, Any] = {"batch_size": batch_size, "device": device}
    options.update(limit=limit, progress=progress)
    out = CorruptionResults(clean=evaluate(model, dataset, **options))
    for name, corruption in zip(names, corruptions, strict=True):
        out.families[name] = str(getattr(corruption, "family", "other"))
        out.results[name] = {
            severity: evaluate(
                model,
                dataset,
                attack=CorruptedImages(corruption, severity, seed, name=name, cache=cache),
                description=f"{name} severity {severity}",
                **options,
            )
            for severity in checked
        }
    return out
