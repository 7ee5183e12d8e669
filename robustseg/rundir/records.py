"""The records of results.json: one cell's scores, one training, one sanity finding.

Every cell belongs to a threat family (:mod:`robustseg.bench.families`), ``family`` with
its ``column``: ``lp`` and ``universal`` cells at an eps (``column`` = ``eps``; the clean
cell is repeated as eps 0 of every L-p and universal row), ``patch`` cells at an area
(``column`` = the area, ``eps`` = the patch's own, 1), ``corruption`` cells at a severity
(``column`` = the severity, ``eps`` = 0). A family's summary rows: ``worst-case`` (the L-p
attacks only), ``worst-case:patch`` (per area, per image the worst of the patch attacks),
``worst-case:corruption`` (per severity, per image the worst corruption) and
``mean-corruption`` (per severity the mean over the corruptions of each score, ``kind``
``mean``; ``column`` 0 is the mean over every severity).

A ``certified`` cell (one training and ``sigma``, certified by ``segcertify``) gives one
:class:`CertifiedCell` per radius, in results.json's ``certified`` list (a lower bound, kept
apart from the attacked ``cells``).

``kind`` is ``clean`` (eps 0: no attack; repeated under every attack so each attack's row is
whole), ``attack``, or ``worst-case`` (attack ``"worst-case"``: per image, the prediction under
whichever listed attack hurt that image most; its ``worst_of`` names those attacks).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

__all__ = [
    "CORRUPTION_WORST",
    "DIAGNOSTIC_CHECKS",
    "MEAN_CORRUPTION",
    "PATCH_WORST",
    "WORST_CASE",
    "CellResult",
    "CertifiedCell",
    "SanityFinding",
    "TrainingRecord",
    "cell_key",
    "certified_key",
]

WORST_CASE = "worst-case"
#: Per area, per image the worst of the patch attacks.
PATCH_WORST = "worst-case:patch"
#: Per severity, per image the worst corruption.
CORRUPTION_WORST = "worst-case:corruption"
#: Per severity (and over all at column 0), the mean of each score over the corruptions.
MEAN_CORRUPTION = "mean-corruption"
#: The gradient-masking checks a record of ``BenchResults.diagnostics`` can name.
DIAGNOSTIC_CHECKS = ("more-iterations", "large-eps", "transfer", "gradient-free")


class _Record:
    """A record of results.json: a dataclass written as a dict of its fields."""

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict."""
        return asdict(self)  # type: ignore[call-overload]


@dataclass
class CellResult(_Record):
    """The scores of one trained (model, defense) under one attack at one eps.

    Attributes:
        miou: dataset-level mean IoU (one confusion matrix over the test set).
        pixel_accuracy: correctly classified valid pixels / valid pixels (aAcc).
        mean_class_accuracy: mean over the classes present in the labels of the class's
            recall (mAcc).
        mean_image_miou: mean over images of each image's own mIoU (NaN-aware).
        dataset_level_miou: for an attack with several runs (``sea``), the dataset-level
            worst case: per image the run chosen greedily to lower the dataset mIoU most;
            ``None`` for other attacks.
        worst_of: for a ``worst-case`` row, the labels of the attacks it is the worst case
            of; ``None`` for other rows.
        family: the threat family (``lp``, ``universal``, ``patch``, ``corruption``).
        column: the cell's column: eps (``lp``, ``universal``; the default), area
            (``patch``) or severity (``corruption``).
        scored_with: for a model scored on its deployed runtime (``score_with``), the
            runtime (``"onnxruntime"``): the scores above are the runtime's; else ``None``.
            A ``worst-case`` row has it where every cell it is the worst of has it (it has
            no ``torch_scores``: the cache keeps the runtime's per-image matrices only).
        torch_scores: then the converted torch model's ``miou``, ``pixel_accuracy`` and
            ``obstacle_as_free`` on the same images.
        runtime_minus_torch: then the runtime's mIoU minus the torch model's.
    """

    model: str
    defense: str
    attack: str
    eps: float
    kind: str
    miou: float
    per_class_iou: dict[str, float]
    pixel_accuracy: float
    obstacle_as_free: float | None
    free_as_obstacle: float | None
    num_images: int
    seconds: float
    train_hash: str
    cell_hash: str
    seed: int
    mean_class_accuracy: float = math.nan
    mean_image_miou: float = math.nan
    dataset_level_miou: float | None = None
    worst_of: list[str] | None = None
    family: str = "lp"
    column: float | None = None
    scored_with: str | None = None
    torch_scores: dict[str, Any] | None = None
    runtime_minus_torch: float | None = None

    def __post_init__(self) -> None:
        if self.column is None:
            self.column = self.eps

    @property
    def key(self) -> str:
        """``model/defense/attack/eps``; ``.../attack/area=0.05`` for a patch cell,
        ``.../name/severity=3`` for a corruption cell."""
        return cell_key(self.model, self.defense, self.attack, self.family, self.column)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CellResult:
        """A cell read back: JSON ``null`` (how NaN is written) is NaN again for the scores
        that always exist; ``obstacle_as_free`` / ``free_as_obstacle`` stay ``None``
        (undefined or not applicable).

        Raises:
            KeyError, TypeError: a field is missing or unknown.
        """
        cell = dict(data)
        for name in ("miou", "pixel_accuracy", "mean_class_accuracy", "mean_image_miou"):
            cell[name] = _undefined_as_nan(cell[name])
        cell["per_class_iou"] = {k: _undefined_as_nan(v) for k, v in cell["per_class_iou"].items()}
        return cls(**cell)


@dataclass
class CertifiedCell(_Record):
    """The certified scores of one training at one ``sigma`` and L2 radius
    (:func:`robustseg.certify.certified_scores`; every definition: docs/certify.md).

    Attributes:
        sigma: the smoothing noise's standard deviation (pixel space).
        radius: the L2 radius (pixel space) the pixels are certified at.
        certified_miou: mIoU with abstained pixels counted as wrong.
        certified_per_class_iou: that IoU per class (NaN where undefined).
        certified_pixel_accuracy: pixels certified as their true class / labelled pixels.
        abstain_rate: abstained pixels / labelled pixels.
        certified_obstacle_as_free: obstacle pixels certified free / obstacle pixels
            (``None`` without a free-space class, or NaN without obstacle pixels).
        certified_free_recall: free pixels certified free / free pixels (``None`` without).
        obstacle_as_free_bound: obstacle pixels not certified as an obstacle class /
            obstacle pixels (``None`` without a free-space class).
        smoothed_miou: the smoothed model's plain mIoU (its majority class, no abstain).
        num_pixels: labelled pixels counted.
        max_radius: the largest radius any pixel of the test images could be certified at
            with this ``n`` and ``alpha`` (``None``: no images); beyond it every pixel
            abstains.
        certifier: the certifier's ``describe()`` (``name``, ``sigma``, ``n0``, ``n``,
            ``alpha``, ``correction``).
        seconds: the time certifying the cell took (every radius together).
    """

    model: str
    defense: str
    sigma: float
    radius: float
    certified_miou: float
    certified_per_class_iou: dict[str, float]
    certified_pixel_accuracy: float
    abstain_rate: float
    certified_obstacle_as_free: float | None
    certified_free_recall: float | None
    obstacle_as_free_bound: float | None
    smoothed_miou: float
    num_images: int
    num_pixels: int
    max_radius: float | None
    certifier: dict[str, Any]
    seconds: float
    train_hash: str
    cell_hash: str
    seed: int

    @property
    def key(self) -> str:
        """``model/defense/certified/sigma=0.25/radius=0.12``."""
        return certified_key(self.model, self.defense, self.sigma, self.radius)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CertifiedCell:
        """A record read back (JSON ``null`` is NaN again for the scores that always exist).

        Raises:
            KeyError, TypeError: a field is missing or unknown.
        """
        cell = dict(data)
        for name in ("certified_miou", "certified_pixel_accuracy", "abstain_rate", "smoothed_miou"):
            cell[name] = _undefined_as_nan(cell[name])
        cell["certified_per_class_iou"] = {
            k: _undefined_as_nan(v) for k, v in cell["certified_per_class_iou"].items()
        }
        return cls(**cell)


def certified_key(model: str, defense: str, sigma: float, radius: float | None = None) -> str:
    """The key of a certified record (``radius=None``: of the cell, every radius).

    Example:
        >>> certified_key("segformer", "gaussian", 0.25, 0.12)
        'segformer/gaussian/certified/sigma=0.25/radius=0.12'
    """
    key = f"{model}/{defense}/certified/sigma={sigma:g}"
    return key if radius is None else f"{key}/radius={radius:g}"


@dataclass
class TrainingRecord(_Record):
    """One trained (model, defense).

    Attributes:
        model_info: the model's ``describe()`` where it has one (the ``onnx`` entry: its
            file, sha256, converter, parity, input convention), else ``None``.
        export: with the bench's ``export`` key, its ONNX file (``path`` relative to the
            output directory, ``sha256``, ``source_sha256`` of the checkpoint, ``settings``,
            ``parity``, and ``int8`` with its own ``path``, ``sha256`` and ``parity``);
            ``None`` (left out of the dict) without.
    """

    model: str
    defense: str
    train_hash: str
    seconds: float
    epochs: int
    best_val_miou: float | None
    checkpoint: str
    model_info: dict[str, Any] | None = None
    export: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (without ``export`` when there is none, as before the
        key existed)."""
        data = asdict(self)
        if data["export"] is None:
            del data["export"]
        return data


@dataclass
class SanityFinding(_Record):
    """A check on the results: ``level`` is ``ok``, ``warning`` or ``info``."""

    level: str
    check: str
    message: str


def cell_key(model: str, defense: str, attack: str, family: str, column: float | None) -> str:
    """The key of a cell in ``missing`` and reports: ``model/defense/attack/eps``, with
    ``area=`` / ``severity=`` before the column of a patch / corruption cell.

    Example:
        >>> cell_key("segformer", "at", "patch", "patch", 0.05)
        'segformer/at/patch/area=0.05'
    """
    prefix = {"patch": "area=", "corruption": "severity="}.get(family, "")
    return f"{model}/{defense}/{attack}/{prefix}{(column or 0.0):g}"


def _undefined_as_nan(value: Any) -> float:
    return math.nan if value is None else float(value)
