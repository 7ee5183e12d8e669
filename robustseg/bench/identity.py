"""The identity of bench results: cache keys built from what runs, not from what was typed.

A training is keyed on the resolved description of each component that determines it:

- the model: its registry entry's signature bound to the given arguments with every default
  applied, a content digest of any local file or directory argument (``pretrained=DIR``),
  and a digest of the source files that define it;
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

A cell adds the test split's description and the attack's ``describe()`` and source.
Source files are read only when robustseg is not a release build (a release's version
stands for its source); a plugin's files are always read. So a default changed in a source
checkout invalidates exactly the trainings and cells of the component that changed, and a
results directory stays valid when it is copied or moved: no key holds the output path.
"""

from __future__ import annotations

import functools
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
from robustseg.bench.config import BenchConfig, ComponentSpec
from robustseg.datasets.base import SegDataset
from robustseg.errors import ConfigError
from robustseg.registry import DATASETS, DEFENSES, MODELS

__all__ = [
    "UNHASHED_KEYS",
    "CacheKeys",
    "attack_identity",
    "config_hash",
    "dataset_source",
    "defense_identity",
    "model_identity",
    "pipeline_digest",
    "threat_identity",
]

_ROOT = Path(__file__).resolve().parents[1]
_PLAIN_HINT = "the bench caches results under their arguments; name components, not objects"
#: The shared code every training and cell runs through (relative to the package).
_PIPELINE = ("engine", "datasets", "metrics.py", "seeding.py", "_modes.py", "bench/_data.py")


def versions_key() -> dict[str, Any]:
    """The library versions every key holds (torchattacks only where an attack uses it)."""
    return {k: v for k, v in library_versions().items() if k != "torchattacks"}


@functools.lru_cache(maxsize=1)
def _pipeline_files() -> tuple[Path, ...]:
    files: list[Path] = []
    for part in _PIPELINE:
        path = _ROOT / part
        files += sorted(path.rglob("*.py")) if path.is_dir() else [path]
    return tuple(files)


def pipeline_digest() -> str:
    """The digest of the shared pipeline's source (see :func:`source_digest`)."""
    return source_digest(_pipeline_files())


def _files_of(*objects: Any) -> list[Path]:
    """The defining files of ``objects`` and of the robustseg modules they import from their
    own sub-package (``pgd.py`` -> ``attacks/losses.py``, ``attacks/_steps.py``, ...)."""
    seen: list[Path] = []
    pending = [f for obj in objects if obj is not None for f in defining_files(obj)]
    while pending:
        file = pending.pop()
        if file in seen:
            continue
        seen.append(file)
        pending += _sibling_imports(file)
    return seen


@functools.lru_cache(maxsize=512)
def _sibling_imports(file: Path) -> tuple[Path, ...]:
    import sys

    if not file.is_relative_to(_ROOT) or file.name == "__init__.py":
        return ()  # only robustseg's own modules are followed
    module = sys.modules.get(".".join(file.relative_to(_ROOT.parent).with_suffix("").parts))
    if module is None or not module.__name__.startswith("robustseg."):
        return ()
    package = module.__name__.rsplit(".", 1)[0] + "."
    found: list[Path] = []
    for value in vars(module).values():
        name = value.__name__ if inspect.ismodule(value) else getattr(value, "__module__", None)
        if not isinstance(name, str) or not name.startswith(package):
            continue
        other = _module_file(sys.modules.get(name))
        if other is not None and other.name != "__init__.py" and other != file:
            found.append(other)
    return tuple(found)


def _module_file(module: Any) -> Path | None:
    path = getattr(module, "__file__", None)
    return Path(path).resolve() if isinstance(path, str) else None


def dataset_source(name: str) -> str | None:
    """The digest of the source of dataset ``name`` outside the shared pipeline (a plugin's
    files, and the robustseg modules they import from their own sub-package), or ``None``
    when every file is in the pipeline's digest already (the built-ins)."""
    pipeline = set(_pipeline_files())
    files = [f for f in _files_of(DATASETS.get(name)) if f not in pipeline]
    return source_digest(files) if files else None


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
            args[key] = {"local_content": digest}
    identity = {"name": spec.name, "args": args, "source": source_digest(_files_of(entry))}
    factory = _factory_source(entry, args)
    if factory is not None:
        identity["factory_source"] = factory
    return identity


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
        "source": source_digest(_files_of(*parts)),
    }


def attack_identity(
    spec: ComponentSpec, eps: float, seed: int, data: Any | None = None
) -> dict[str, Any]:
    """The resolved attack at ``eps`` (for the test split ``data``): ``describe()`` and its
    source (torchattacks' version for the adapter)."""
    from robustseg.bench.families import create_attack

    attack = create_attack(spec, seed, {"eps": eps}, data)
    identity: dict[str, Any] = {
        "name": spec.name,
        "describe": attack.describe(),
        "source": source_digest(_files_of(attack)),
    }
    if type(attack).__module__.endswith("torchattacks_adapter"):
        identity["torchattacks"] = library_versions().get("torchattacks")
    return identity


def threat_identity(
    family: str, spec: ComponentSpec, column: float, seed: int, data: Any | None = None
) -> dict[str, Any]:
    """The resolved identity of a cell of a family other than ``lp``: the attack (or
    corruption) as created for the cell, ``describe()`` and source, with its family and
    column."""
    from robustseg.bench.families import PlannedCell, create_threat

    threat = create_threat(PlannedCell(family, spec, column), seed, data)
    parts = (threat, getattr(threat, "corruption", None))
    return {
        "name": spec.name,
        "family": family,
        "column": float(column),
        "describe": threat.describe(),
        "source": source_digest(_files_of(*parts)),
    }


def _train_settings(config: BenchConfig, *, device: str) -> dict[str, Any]:
    from robustseg.engine import TrainConfig

    train = TrainConfig(
        **{"epochs": config.epochs, "seed": config.seed, "device": device, **config.train}
    )
    hashed = getattr(train, "hashed", None)
    if callable(hashed):
        return dict(hashed())
    dump = train.model_dump() if hasattr(train, "model_dump") else vars(train)
    return {k: v for k, v in dump.items() if k not in ("device", "progress")}


#: Config keys that do not change any result: where results are written, and the memory
#: budget of evaluation (micro-batching scores each image alone, at any batch size).
UNHASHED_KEYS = ("out", "max_memory")


def config_hash(config: BenchConfig) -> str:
    """The hash of a bench config: every key but :data:`UNHASHED_KEYS` (where results are
    written and the memory budget are no part of what they are), with the library versions."""
    typed = {k: v for k, v in config.to_dict().items() if k not in UNHASHED_KEYS}
    try:
        return stable_hash({"config": typed, "versions": versions_key()})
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
        }
        source = dataset_source(config.dataset)
        if source is not None:  # a plugin's dataset: its own files determine the data
            self.data_key["source"] = source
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

        Args:
            train_hash: the training's key.
            attack: the attack (for a corruption, a spec of its name), or ``None``.
            eps: the cell's column: eps, or for ``family`` ``patch`` the area, for
                ``corruption`` the severity.
            family: the threat family (:mod:`robustseg.bench.families`); the keys of
                ``lp`` and clean cells hold no family (they are what they were before
                families existed).
        """
        if attack is None or family in ("lp", "clean"):
            identity = None if attack is None else self.attack_identity(attack, eps)
            return self.evaluation_hash(train_hash, identity, eps)
        memo = (_spec_key(attack), family, float(eps))
        if memo not in self._threats:
            self._threats[memo] = threat_identity(
                family, attack, eps, self.config.seed, self.test_data
            )
        fit = self.fit_key if family in ("universal", "patch") else None
        return self.evaluation_hash(
            train_hash, self._threats[memo], eps, family=family, column=float(eps), fit=fit
        )

    def evaluation_hash(
        self, train_hash: str, identity: dict[str, Any] | None, eps: float, **extra: Any
    ) -> str:
        """The key of an evaluation of a training on the test split under the attack whose
        resolved identity is ``identity`` (``None``: clean); ``extra`` entries (plain
        values) tell apart evaluations that are no cell of the grid (a diagnostic's)."""
        return stable_hash(
            {
                "train_hash": train_hash,
                "test": self.test_key,
                "attack": identity,
                "eps": eps,
                "seed": self.config.seed,
                "versions": self.versions,
                "pipeline": self.pipeline,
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
