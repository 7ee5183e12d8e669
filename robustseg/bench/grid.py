"""A bench config made ready to run: components checked, splits built, cache keys known."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import torch

from robustseg.bench.components import ComponentSpec
from robustseg.bench.config import BenchConfig
from robustseg.bench.families import PlannedCell, attacks_of, check_threats, plan_cells
from robustseg.bench.identity import CacheKeys, config_hash
from robustseg.bench.splits import InMemoryDataset, build_split, build_train_val
from robustseg.bench.strong import with_strong
from robustseg.datasets.base import SegDataset
from robustseg.engine import distributed as _dist
from robustseg.errors import ConfigError
from robustseg.registry import DEFENSES, MODELS, check_arguments
from robustseg.rundir.gallery import main_eps

__all__ = ["PreparedGrid", "prepare"]

logger = logging.getLogger(__name__)


@dataclass
class PreparedGrid:
    """What every worker of one bench config builds first: splits, cache keys, device.

    The test split is described at once (its description is part of every cell key) but
    loaded into memory only when a cell is evaluated, so a fully cached rerun never renders
    or reads a test image.

    Attributes:
        config: the bench config, with the attacks ``strong`` adds.
        train_set: the training split.
        val_set: the validation split, or ``None``.
        test_split: the test split as built (not loaded).
        keys: the :class:`~robustseg.bench.identity.CacheKeys` of the grid.
        config_hash: the hash of the config (without ``out``).
        device: this process's device.
    """

    config: BenchConfig
    train_set: SegDataset
    val_set: SegDataset | None
    test_split: SegDataset
    keys: CacheKeys
    config_hash: str
    device: torch.device
    _test_set: InMemoryDataset | None = field(default=None, repr=False)

    @property
    def test_set(self) -> InMemoryDataset:
        """The test split, loaded into memory on first use (shared by every cell)."""
        if self._test_set is None:
            self._test_set = InMemoryDataset.from_dataset(self.test_split)
        return self._test_set

    def trainings(self) -> list[tuple[ComponentSpec, ComponentSpec]]:
        """The (model, defense) pairs of the grid, each trained once, in grid order."""
        return [(m, d) for m in self.config.models for d in self.config.defenses]

    def cell_plan(self) -> list[PlannedCell]:
        """The cells of one training: clean first, then every (attack, eps > 0) of the L-p
        and universal attacks, every (patch attack, area), every (corruption, severity)
        (:func:`~robustseg.bench.families.plan_cells`)."""
        return plan_cells(self.config)

    def cell_hash(self, train_hash: str, cell: PlannedCell) -> str:
        """The cache key of ``cell`` of the training ``train_hash``."""
        return self.keys.cell_hash(train_hash, cell.attack, cell.column, family=cell.family)

    def is_gallery_cell(self, cell: PlannedCell) -> bool:
        """Whether the report's gallery is captured with this cell: the first L-p attack at
        the main eps (:func:`~robustseg.rundir.gallery.main_eps`)."""
        lp = attacks_of(self.config, "lp")
        return (
            cell.family == "lp"
            and bool(lp)
            and cell.attack == lp[0]
            and cell.column == main_eps(self.config.eps)
        )


def _note_untrained_rows(config: BenchConfig) -> None:
    """Say that ``[train]`` settings (``freeze``, ``lr`` ...) do nothing for the rows of a
    defense that does not train (``as-is``): those rows are the model as it is."""
    untrained = [
        d.display for d in config.defenses if not getattr(DEFENSES.get(d.name), "trains", True)
    ]
    if untrained and config.train:
        logger.warning(
            "the [train] settings %s are unused by the %s row(s): that model is evaluated "
            "as it is, untrained",
            ", ".join(sorted(config.train)),
            ", ".join(untrained),
        )


def _check_runtime_scoring(config: BenchConfig) -> None:
    """Refuse a model scored on its deployed file (``score_with``) with a defense that trains:
    the trained weights are not in that file."""
    scored = [m for m in config.models if m.args.get("score_with") is not None]
    for model in scored:
        for defense in config.defenses:
            if getattr(DEFENSES.get(defense.name), "trains", True):
                raise ConfigError(
                    f"The `models` entry '{model.display}' is scored on its file "
                    f"(score_with={model.args['score_with']!r}), but defense "
                    f"'{defense.display}' trains it: the trained weights are not in that file",
                    hint='use defenses=["as-is"] for it, or export the trained model and '
                    "enter that file",
                )


def _check_num_classes(config: BenchConfig, num_classes: int) -> None:
    """Refuse model ``args`` that set another ``num_classes`` than the dataset's: the bench
    builds every model for the dataset's classes."""
    for spec in config.models:
        given = spec.args.get("num_classes", num_classes)
        if isinstance(given, bool) or given != num_classes:
            raise ConfigError(
                f"Expected the `models` entry '{spec.display}' to leave out `num_classes` "
                f"(the dataset's {num_classes}), but its args set num_classes={given!r}",
                hint=f"dataset '{config.dataset}' has {num_classes} classes: remove "
                "num_classes from the model's args",
            )


def prepare(config: BenchConfig) -> PreparedGrid:
    """Check names and arguments, build the splits and the cache keys of a bench config.

    Every component is created (every attack at every eps) before any work starts, so bad
    arguments (``steps=0``, ``lam=-1``, ...) fail now, not hours later. With ``strong``
    the grid's config is the given one with the strong attacks appended
    (:func:`~robustseg.bench.strong.with_strong`); ``config_hash`` stays the given one's.

    Raises:
        ConfigError: unknown names or bad arguments.
        DataError: unreadable data.
    """
    from robustseg.engine import resolve_device

    _dist.init()
    device = resolve_device(config.device)
    for spec in config.models:
        kwargs = {"num_classes": 2, **spec.args}  # the dataset's num_classes comes later
        check_arguments(MODELS.get(spec.name), kwargs, what=f"model '{spec.name}'")
    _check_runtime_scoring(config)
    train_set, val_set = build_train_val(config)
    _check_num_classes(config, train_set.num_classes)
    if val_set is None and config.val_split:
        logger.warning(
            "dataset %s has no split '%s' and val_fraction is 0: training without "
            "validation (no early stopping)",
            config.dataset,
            config.val_split,
        )
    test_split = build_split(config, config.test_split, train=False)
    check_threats(config)
    _note_untrained_rows(config)
    given_hash = config_hash(config)  # of the config as given: bench.json's
    config = with_strong(config, test_split.num_classes)  # strong: sea (+ adv-lib) attacks
    keys = CacheKeys(config, train_set, val_set, test_split)
    prep = PreparedGrid(config, train_set, val_set, test_split, keys, given_hash, device)
    for model_spec, defense_spec in prep.trainings():  # creates (checks) every component
        train_hash = keys.train_hash(model_spec, defense_spec)
        for cell in prep.cell_plan():
            prep.cell_hash(train_hash, cell)
    return prep
