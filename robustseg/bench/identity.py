"""The identity of bench results: cache keys built from what runs, not from what was typed.

A training is keyed on the resolved description of each component that determines it:

- the model: its registry entry's signature bound to the given arguments with every default
  applied, a content digest of any local file or directory argument (``pretrained=DIR``;
  an ONNX file's external-data files too), and a digest of the source files that define it;
- the data: the ``describe()`` of the built training and validation splits (dataset class,
  size, transforms, augmentation, generator version, files...) and, for a dataset defined
  outside the shared pipeline (a plugin's), the digest of its source files (a built-in
  dataset's source is part of the pipeline's digest);
- the defense: its ``describe()`` (parameters with their defaults, the training attack's
  ``describe()``, the distance's) and the source files of the defense, its attack and its
  distance;
- the training settings (the engine's ``TrainConfig`` with its defaults), the seed;
- the library versions and a digest of the shared pipeline's source (engine, metrics,
  datasets).

A cell adds the test split's description, the attack's ``describe()`` and source, its
threat family and column; a ``certified`` cell the certifier's ``describe()`` (``sigma``,
``n0``, ``n``, ``alpha``, ``correction``) and source, and the source of what it caches
(:mod:`robustseg.bench.certified_counts`), but not its radii: one cell serves every radius.
Every key, and the config hash, also holds the cache format
(:mod:`robustseg.bench.cache_format`), so the keys of two formats never collide.
Source files are read only when robustseg is not a release build (a release's version
stands for its source); a plugin's files are always read. So a default changed in a source
checkout invalidates exactly the trainings and cells of the component that changed, and a
results directory stays valid when it is copied or moved: no key holds the output path.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from robustseg._provenance import (
    defining_files,
    library_versions,
    path_digest,
    source_digest,
    stable_hash,
)
from robustseg.attacks.creation import create_attack
from robustseg.attacks.traits import FITTED_FAMILIES
from robustseg.bench.cache_format import CACHE_FORMAT
from robustseg.bench.components import ComponentSpec
from robustseg.bench.config import BenchConfig
from robustseg.bench.families import CERTIFIED, PlannedCell, create_threat
from robustseg.bench.source_files import component_files, dataset_source, pipeline_digest
from robustseg.datasets.base import SegDataset
from robustseg.errors import ConfigError
from robustseg.registry import DEFENSES, MODELS

__all__ = [
    "UNHASHED_KEYS",
    "CacheKeys",
    "attack_identity",
    "config_hash",
    "defense_identity",
    "model_identity",
    "threat_identity",
]

_PLAIN_HINT = "the bench caches results under their arguments; name components, not objects"


def versions_key() -> dict[str, Any]:
    """The library versions every key holds (torchattacks only where an attack uses it)."""
    return {k: v for k, v in library_versions().items() if k != "torchattacks"}


def model_identity(spec: ComponentSpec, num_classes: int) -> dict[str, Any]:
    """The resolved model: bound arguments with defaults (a local file or directory as the
    digest of its content), and the digest of its source."""
    entry = MODELS.get(spec.name)
    args: dict[str, Any] = {"num_classes": num_classes, **spec.args}
    try:
        bound = inspect.signature(entry).bind_partial(**args)
        bound.apply_defaults()
        args = dict(bound.arguments)
    except (TypeError, ValueError):
        pass  # no signature (a builtin) or arguments check_arguments already refused
    for key, value in args.items():
        # A local file or directory stands for its content, wherever it is.
        if isinstance(value, (str, os.PathLike)) and (digest := path_digest(value)) is not None:
            args[key] = {"local_content": digest, **_external_data(Path(value))}
    return {
        "name": spec.name,
        "args": args,
        "source": source_digest(component_files(entry)),
        "factory_source": _factory_source(entry, args),
    }


def _external_data(file: Path) -> dict[str, Any]:
    """``{"external_data": {name: digest}}`` of the external-data files an ONNX file's
    weights are in (they are its content too; a missing one: ``None``), or ``{}`` (no such
    files, not an ONNX file, or one that does not parse: the entry names that error)."""
    if file.suffix.lower() != ".onnx" or not file.is_file():
        return {}
    try:
        import onnx

        from robustseg.models.onnx.graph_file import external_files

        graph = onnx.load(str(file), load_external_data=False)
        files = external_files(graph, file.parent)
    except Exception:  # onnx missing or a bad file: the entry's own error, when built
        return {}
    digests = {f.relative_to(file.parent).as_posix(): path_digest(f) for f in files}
    return {"external_data": digests} if digests else {}


def _factory_source(entry: Any, args: Mapping[str, Any]) -> str | None:
    """For the ``factory`` model entry, the digest of the user's module that builds the
    model (editing it changes the model), else ``None``.

    Raises:
        ConfigError: a ``factory`` that cannot be imported.
    """
    from robustseg.models.factory import from_factory, import_factory

    if entry is not from_factory or not isinstance(args.get("factory"), str):
        return None
    function = import_factory(args["factory"])
    try:
        files = [Path(inspect.getfile(function)).resolve()]
    except TypeError:  # a builtin: no source file to digest
        return None
    return source_digest(files + defining_files(function))


def defense_identity(spec: ComponentSpec) -> dict[str, Any]:
    """The resolved defense: ``describe()`` and the source of it, its attack and distance."""
    defense = DEFENSES.create(spec.name, **spec.args)
    parts = (defense, getattr(defense, "attack", None), getattr(defense, "distance", None))
    return {
        "name": spec.name,
        "describe": defense.describe(),
        "source": source_digest(component_files(*parts)),
    }


def _threat_described(threat: Any, *parts: Any) -> dict[str, Any]:
    """An attack's (or corruption's) ``describe()``, its source and, for the torchattacks
    adapter, torchattacks' version (``None`` for every other threat)."""
    adapter = type(threat).__module__.endswith("torchattacks_adapter")
    return {
        "describe": threat.describe(),
        "source": source_digest(component_files(threat, *parts)),
        "torchattacks": library_versions().get("torchattacks") if adapter else None,
    }


def attack_identity(
    spec: ComponentSpec, eps: float, seed: int, data: Any | None = None
) -> dict[str, Any]:
    """The resolved attack at ``eps`` (for the test split ``data``): ``describe()`` and its
    source (torchattacks' version for the adapter)."""
    attack = create_attack(spec, eps=eps, data=data, seed=seed)
    return {"name": spec.name, **_threat_described(attack)}


def threat_identity(
    family: str, spec: ComponentSpec, column: float, seed: int, data: Any | None = None
) -> dict[str, Any]:
    """The resolved identity of a cell of any family but ``clean``: the attack (or
    corruption) as created for the cell, ``describe()`` and source, with its family and
    column."""
    threat = create_threat(PlannedCell(family, spec, column), seed, data)
    parts = [getattr(threat, "corruption", None)]
    if family == CERTIFIED:  # the cached counts are that module's
        from robustseg.bench.certified_counts import count_rows

        parts.append(count_rows)
    return {
        "name": spec.name,
        "family": family,
        "column": float(column),
        **_threat_described(threat, *parts),
    }


def _train_settings(config: BenchConfig, *, device: str) -> dict[str, Any]:
    from robustseg.engine import TrainConfig

    train = TrainConfig(
        **{"epochs": config.epochs, "seed": config.seed, "device": device, **config.train}
    )
    return train.hashed()


#: Config keys that do not change any result: where results are written, the memory
#: budget of evaluation (micro-batching scores each image alone, at any batch size), and
#: the ONNX files written beside them.
UNHASHED_KEYS = ("out", "max_memory", "export")


def config_hash(config: BenchConfig) -> str:
    """The hash of a bench config: every key but :data:`UNHASHED_KEYS` (where results are
    written and the memory budget are no part of what they are), with the library versions
    and the cache format. A config without ``certify`` hashes as before the key existed.

    Raises:
        ConfigError: a value that is not plain (an object in a component's arguments).
    """
    typed = {k: v for k, v in config.to_dict().items() if k not in UNHASHED_KEYS}
    if typed.get("certify") is None:
        typed.pop("certify", None)
    try:
        return stable_hash(
            {"config": typed, "versions": versions_key(), "cache_format": CACHE_FORMAT}
        )
    except TypeError as exc:
        raise ConfigError(
            f"Expected plain values (numbers, strings, lists, tables) in a bench config: {exc}",
            hint=_PLAIN_HINT,
        ) from None


class CacheKeys:
    """Builds the cache keys (hashes) of a grid's trainings and cells.

    Args:
        config: the bench config.
        train_set, val_set, test_set: the built splits (only described, never loaded).

    Raises:
        ConfigError: a component's arguments are invalid.
    """

    def __init__(
        self,
        config: BenchConfig,
        train_set: SegDataset,
        val_set: SegDataset | None,
        test_set: SegDataset,
    ) -> None:
        self.config = config
        self.versions = versions_key()
        self.pipeline = pipeline_digest()
        self.data_key = {
            "dataset": config.dataset,
            "dataset_args": dict(config.dataset_args),
            "train": train_set.describe(),
            "val": val_set.describe() if val_set is not None else None,
            # A plugin's dataset: its own files determine the data (None for built-ins,
            # whose files are in the pipeline's digest).
            "source": dataset_source(config.dataset),
        }
        self.test_key = test_set.describe()
        #: The test split (described, not loaded): its ignore index and free class.
        self.test_data = test_set
        self.train_settings = _train_settings(config, device=config.device)
        self.num_classes = train_set.num_classes
        self._train: dict[tuple[str, str], str] = {}
        self._attacks: dict[tuple[str, float], dict[str, Any]] = {}
        self._threats: dict[tuple[str, str, float], dict[str, Any]] = {}
        #: What a fitted attack's fit depends on besides the training: the split it is
        #: fitted on (augmentation included) and the batches.
        self.fit_key = {"train": train_set.describe(), "batch_size": config.eval_batch_size}

    def train_hash(self, model: ComponentSpec, defense: ComponentSpec) -> str:
        """The key of the training of ``model`` with ``defense``."""
        memo = (_spec_key(model), _spec_key(defense))
        if memo not in self._train:
            # A defense that does not train (as-is) saves the given model: the training data
            # and settings do not determine it, so changing them must not change its key.
            trains = getattr(DEFENSES.get(defense.name), "trains", True)
            self._train[memo] = stable_hash(
                {
                    "data": self.data_key if trains else None,
                    "model": model_identity(model, self.num_classes),
                    "defense": defense_identity(defense),
                    "train": self.train_settings if trains else None,
                    "seed": self.config.seed,
                    "versions": self.versions,
                    "pipeline": self.pipeline,
                    "cache_format": CACHE_FORMAT,
                }
            )
        return self._train[memo]

    def attack_identity(self, attack: ComponentSpec, eps: float) -> dict[str, Any]:
        """The resolved identity of ``attack`` at ``eps`` (:func:`attack_identity`), memoised."""
        memo = (_spec_key(attack), float(eps))
        if memo not in self._attacks:
            self._attacks[memo] = attack_identity(attack, eps, self.config.seed, self.test_data)
        return self._attacks[memo]

    def cell_hash(
        self, train_hash: str, attack: ComponentSpec | None, eps: float, family: str = "lp"
    ) -> str:
        """The key of one cell: a training scored clean (``attack=None``) or attacked.

        Every cell's key holds its family and column, and the fit's data (``None`` but for
        the fitted families ``universal`` and ``patch``).

        Args:
            train_hash: the training's key.
            attack: the attack (for a corruption, a spec of its name), or ``None``.
            eps: the cell's column: eps, or for ``family`` ``patch`` the area, for
                ``corruption`` the severity.
            family: the threat family (:mod:`robustseg.bench.families`); ``clean`` when
                ``attack`` is ``None``.

        Returns:
            The cell's key.
        """
        family = "clean" if attack is None else family
        identity = None if attack is None else self.threat_identity(family, attack, eps)
        fit = self.fit_key if family in FITTED_FAMILIES else None
        return self.evaluation_hash(
            train_hash, identity, eps, family=family, column=float(eps), fit=fit
        )

    def threat_identity(self, family: str, attack: ComponentSpec, column: float) -> dict[str, Any]:
        """The resolved identity of ``attack`` in ``family`` at ``column``
        (:func:`threat_identity`), memoised."""
        memo = (_spec_key(attack), family, float(column))
        if memo not in self._threats:
            self._threats[memo] = threat_identity(
                family, attack, column, self.config.seed, self.test_data
            )
        return self._threats[memo]

    def evaluation_hash(
        self, train_hash: str, identity: dict[str, Any] | None, eps: float, **extra: Any
    ) -> str:
        """The key of an evaluation of a training on the test split under the attack whose
        resolved identity is ``identity`` (``None``: clean).

        Args:
            train_hash: the training's key.
            identity: the attack's resolved identity, or ``None``.
            eps: the evaluation's eps (or column).
            extra: plain values that tell evaluations apart: a cell's family, column and
                fit (:meth:`cell_hash`), a diagnostic's source model.

        Returns:
            The evaluation's key.
        """
        return stable_hash(
            {
                "train_hash": train_hash,
                "test": self.test_key,
                "attack": identity,
                "eps": eps,
                "seed": self.config.seed,
                "versions": self.versions,
                "pipeline": self.pipeline,
                "cache_format": CACHE_FORMAT,
                **extra,
            }
        )


def _spec_key(spec: ComponentSpec) -> str:
    """The memo key of a component; its arguments must be plain values (as in TOML).

    Raises:
        ConfigError: an argument that is not a JSON value (an object cannot be identified
            across runs, so it cannot be cached).
    """
    args: Mapping[str, Any] = spec.args
    try:
        return stable_hash({"name": spec.name, "args": dict(args)})
    except TypeError as exc:
        raise ConfigError(
            f"Expected plain values (numbers, strings, lists, tables) as the arguments of "
            f"'{spec.name}' in a bench config: {exc}",
            hint=_PLAIN_HINT,
        ) from None
