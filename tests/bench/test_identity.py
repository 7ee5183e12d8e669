"""Cache identity: keys follow what runs (resolved defaults, source), never the output path."""

from __future__ import annotations

import importlib.util
import itertools
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import pytest
from bench_helpers import tiny_config

import robustseg
from robustseg._atomic import atomic_write_json, json_ready
from robustseg._provenance import path_digest, stable_hash
from robustseg.bench import BenchConfig, ComponentSpec
from robustseg.bench.grid import PreparedGrid, prepare
from robustseg.bench.identity import config_hash
from robustseg.errors import ConfigError
from robustseg.registry import DEFENSES


def keys_config(out: Path, **changes: object) -> BenchConfig:
    return tiny_config(
        out,
        **{
            "max_train_items": 4,
            "max_test_items": 4,
            "defenses": (ComponentSpec("none"), ComponentSpec("at"), ComponentSpec("hidden-at")),
            "attacks": (ComponentSpec("pgd", {"steps": 2}), ComponentSpec("fgsm")),
            "eps": (0.0, 0.02),
            "dataset_args": {"num_items": 4},
            "train": {},
            "eval_batch_size": BenchConfig().eval_batch_size,
            **changes,
        },
    )  # type: ignore[arg-type]


def grid_keys(prep: PreparedGrid) -> dict[str, dict[str, str]]:
    """Per defense label: its train hash and every cell hash (``train`` + ``attack@eps``)."""
    out: dict[str, dict[str, str]] = {}
    for model, defense in prep.trainings():
        train_hash = prep.keys.train_hash(model, defense)
        keys = {"train": train_hash}
        for cell in prep.cell_plan():
            name = "clean" if cell.attack is None else f"{cell.attack.display}@{cell.column:g}"
            keys[name] = prep.cell_hash(train_hash, cell)
        out[defense.display] = keys
    return out


def changed(before: dict[str, dict[str, str]], after: dict[str, dict[str, str]]) -> set[str]:
    return {f"{d}/{k}" for d, keys in before.items() for k, v in keys.items() if after[d][k] != v}


def all_of(defense: str, prep: PreparedGrid) -> set[str]:
    return {f"{defense}/{k}" for k in grid_keys(prep)[defense]}


# ---------------------------------------------------------------------- resolved arguments
def test_explicit_defaults_give_the_same_keys_as_omitted_ones(tmp_path: Path) -> None:
    prep = prepare(keys_config(tmp_path / "a"))
    explicit = keys_config(
        tmp_path / "b",
        models=(ComponentSpec("segformer", {"variant": "tiny", "pretrained": None}),),
        defenses=(
            ComponentSpec("none", {"ignore_index": 255}),
            ComponentSpec("at", {"attack": {"name": "pgd", "eps": 0.01, "steps": 3}}),
            ComponentSpec("hidden-at", {"lam": 1.0, "detach_clean": True}),
        ),
        train={"lr": prep.keys.train_settings["lr"]},
    )
    assert grid_keys(prepare(explicit)) == grid_keys(prep)


def test_a_registered_variant_with_another_default_invalidates_only_its_entries(
    tmp_path: Path,
) -> None:
    config = keys_config(tmp_path / "out")
    before = grid_keys(prepare(config))

    hidden_at = DEFENSES.get("hidden-at")

    class LooseHiddenAT(hidden_at):  # type: ignore[misc, valid-type]
        """hidden-at whose clean branch is not detached by default."""

        def __init__(self, **kwargs: object) -> None:
            super().__init__(**{"detach_clean": False, **kwargs})  # type: ignore[arg-type]

    with DEFENSES.scope():
        DEFENSES.register("hidden-at", obj=LooseHiddenAT, override=True)
        after = grid_keys(prepare(config))
    assert changed(before, after) == all_of("hidden-at", prepare(config))


def test_a_local_pretrained_directory_is_keyed_on_its_content(tmp_path: Path) -> None:
    weights = tmp_path / "weights"
    weights.mkdir()
    (weights / "config.json").write_text("{}")
    model = ComponentSpec("segformer", {"variant": "tiny", "pretrained": str(weights)})
    config = keys_config(tmp_path / "out", models=(model,), defenses=(ComponentSpec("none"),))
    first = grid_keys(prepare(config))
    (weights / "config.json").write_text('{"hidden_sizes": [8]}')
    assert changed(first, grid_keys(prepare(config))) == {f"none/{k}" for k in first["none"]}
    edited = grid_keys(prepare(config))
    moved = tmp_path / "elsewhere"
    weights.rename(moved)  # the same content at another path is the same model
    spec = ComponentSpec("segformer", {"variant": "tiny", "pretrained": str(moved)})
    assert grid_keys(prepare(replace(config, models=(spec,)))) == edited
    assert path_digest(tmp_path / "no-such-dir") is None


def test_an_object_argument_is_refused_with_its_component_named(tmp_path: Path) -> None:
    model = ComponentSpec("segformer", {"variant": "tiny", "config": {"act": object()}})
    with pytest.raises(ConfigError, match=r"Expected plain values .*\['act'\] is a object"):
        prepare(keys_config(tmp_path / "out", models=(model,)))


# ---------------------------------------------------------------------- source fingerprints
PLUGIN = textwrap.dedent(
    '''
    from robustseg.registry import DEFENSES

    SCALE = 1.0


    class ScratchAT(DEFENSES.get("at")):
        """AT whose loss is scaled (a scratch plugin)."""

        name = "scratch-at"

        def __init__(self, *, weight: float = 0.5, **kwargs):
            super().__init__(**kwargs)
            self.weight = weight

        def params(self):
            return {"weight": self.weight, **super().params()}

        def loss(self, model, images, labels, *, sample_ids=None):
            loss, logs = super().loss(model, images, labels, sample_ids=sample_ids)
            return loss * SCALE * self.weight, logs
    '''
)


def load_plugin(path: Path, text: str) -> type:
    path.write_text(text)
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 1_000_000))
    spec = importlib.util.spec_from_file_location("scratch_plugin", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["scratch_plugin"] = module
    spec.loader.exec_module(module)
    return module.ScratchAT  # type: ignore[no-any-return]


def test_editing_a_plugin_file_invalidates_exactly_its_entries(tmp_path: Path) -> None:
    file = tmp_path / "scratch_plugin.py"
    config = keys_config(
        tmp_path / "out",
        defenses=(ComponentSpec("none"), ComponentSpec("at"), ComponentSpec("scratch-at")),
    )
    edits = [
        PLUGIN,
        PLUGIN.replace("SCALE = 1.0", "SCALE = 2.0"),  # code only: describe() is the same
        PLUGIN.replace("weight: float = 0.5", "weight: float = 0.25"),  # a default
    ]
    seen = []
    try:
        with DEFENSES.scope():
            for text in edits:
                DEFENSES.register("scratch-at", obj=load_plugin(file, text), override=True)
                prep = prepare(config)
                seen.append(grid_keys(prep))
    finally:
        sys.modules.pop("scratch_plugin", None)
    for before, after in itertools.pairwise(seen):
        assert changed(before, after) == all_of("scratch-at", prep)


FACTORY = """
from torch import nn

WIDTH = 4


def build(num_classes):
    return nn.Sequential(nn.Conv2d(3, WIDTH, 3, padding=1), nn.Conv2d(WIDTH, num_classes, 1))
"""


def test_editing_a_factory_module_invalidates_exactly_its_entries(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    file = tmp_path / "scratch_factory.py"
    monkeypatch.syspath_prepend(str(tmp_path))
    factory = ComponentSpec("factory", {"factory": "scratch_factory:build"})
    config = keys_config(tmp_path / "out", models=(factory,), defenses=(ComponentSpec("none"),))
    seen = []
    try:
        for text in (FACTORY, FACTORY.replace("WIDTH = 4", "WIDTH = 8")):
            file.write_text(text)
            os.utime(file, ns=(file.stat().st_atime_ns, file.stat().st_mtime_ns + 1_000_000))
            prep = prepare(config)
            seen.append(grid_keys(prep))
        seen.append(grid_keys(prepare(config)))  # unedited: the same keys
    finally:
        sys.modules.pop("scratch_factory", None)
    assert changed(seen[0], seen[1]) == all_of("none", prep)
    assert seen[1] == seen[2]


SCRIPT = """
import json, sys
from pathlib import Path
sys.path.insert(0, {tests!r})
from test_identity import grid_keys, keys_config
from robustseg.bench.grid import prepare
import robustseg
assert robustseg.__file__.startswith({src!r}), robustseg.__file__
print(json.dumps(grid_keys(prepare(keys_config(Path({out!r}))))))
"""


def keys_of_copy(src: Path, out: Path) -> dict[str, dict[str, str]]:
    script = SCRIPT.format(tests=str(Path(__file__).parent), out=str(out), src=str(src))
    env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-c", script],
        env=env,
        cwd=src,  # not the checkout: its robustseg would come first on sys.path
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


@pytest.mark.slow
def test_a_default_changed_in_a_scratch_copy_invalidates_exactly_the_affected_entries(
    tmp_path: Path,
) -> None:
    src = tmp_path / "src"
    shutil.copytree(
        Path(robustseg.__file__).parent,
        src / "robustseg",
        ignore=shutil.ignore_patterns("__pycache__"),
    )
    before = keys_of_copy(src, tmp_path / "out")
    assert before == grid_keys(prepare(keys_config(tmp_path / "out")))  # a copy is the same
    hidden_at = src / "robustseg" / "defenses" / "hidden_at.py"
    text = hidden_at.read_text()
    assert text.count("detach_clean: bool = True") == 1
    hidden_at.write_text(text.replace("detach_clean: bool = True", "detach_clean: bool = False"))
    after = keys_of_copy(src, tmp_path / "out")
    assert changed(before, after) == {f"hidden-at/{k}" for k in before["hidden-at"]}
    pgd = src / "robustseg" / "attacks" / "pgd.py"
    pgd.write_text(pgd.read_text() + "\n# an edit of the PGD source\n")
    edited = keys_of_copy(src, tmp_path / "out")
    # at and hidden-at train with PGD (all their entries); none is only evaluated with it,
    # and with FGSM, whose module uses pgd.py's loss resolution; none's training stays
    trained_with_pgd = {f"{d}/{k}" for d in ("at", "hidden-at") for k in before[d]}
    assert changed(after, edited) == trained_with_pgd | {"none/pgd@0.02", "none/fgsm@0.02"}


# ---------------------------------------------------------------------- the output path
def test_the_output_path_is_no_part_of_the_config_hash(tmp_path: Path) -> None:
    here = keys_config(tmp_path / "a" / "out")
    there = keys_config(Path("out"))
    assert config_hash(here) == config_hash(there)
    assert config_hash(replace(here, seed=1)) != config_hash(here)
    assert grid_keys(prepare(here)) == grid_keys(prepare(there))


# ---------------------------------------------------------------------- one JSON policy
def test_stable_hash_is_canonical_and_strict() -> None:
    assert stable_hash({"a": (1, 2.5), "b": Path("x/y")}) == stable_hash(
        {"b": "x/y", "a": [1, 2.5]}
    )
    assert stable_hash([math.nan]) == stable_hash([None]) == stable_hash([math.inf])
    with pytest.raises(TypeError, match=r"value\['bad'\] is a object"):
        stable_hash({"bad": object()})


def test_json_files_are_standard_json(tmp_path: Path) -> None:
    path = atomic_write_json(tmp_path / "x.json", {"miou": math.nan, "eps": (0.0, math.inf)})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"miou": None, "eps": [0.0, None]}
    assert json_ready({"p": Path("a") / "b"}) == {"p": "a/b"}


DATASET_PLUGIN = textwrap.dedent(
    '''
    from robustseg.registry import DATASETS

    NOTE = "first"


    def scratch_data(**kwargs):
        """The synthetic scenes under another name (a scratch dataset plugin)."""
        return DATASETS.get("synthetic-indoor")(**kwargs)
    '''
)


def test_editing_a_dataset_plugin_file_retrains_and_builtin_data_keys_stay(
    tmp_path: Path,
) -> None:
    from robustseg.registry import DATASETS

    file = tmp_path / "scratch_data.py"
    config = keys_config(tmp_path / "out", dataset="scratch-data")
    seen = []
    try:
        with DATASETS.scope():
            for text in (DATASET_PLUGIN, DATASET_PLUGIN.replace('"first"', '"second"')):
                file.write_text(text)
                os.utime(file, ns=(file.stat().st_atime_ns, file.stat().st_mtime_ns + 10**6))
                spec = importlib.util.spec_from_file_location("scratch_data", file)
                assert spec is not None and spec.loader is not None
                module = importlib.util.module_from_spec(spec)
                sys.modules["scratch_data"] = module
                spec.loader.exec_module(module)
                DATASETS.register("scratch-data", obj=module.scratch_data, override=True)
                prep = prepare(config)
                assert "source" in prep.keys.data_key
                seen.append(grid_keys(prep))
    finally:
        sys.modules.pop("scratch_data", None)
    before, after = seen
    trained = {f"{d}/train" for d in before}
    assert trained <= changed(before, after)  # code only: describe() is the same
    builtin = prepare(keys_config(tmp_path / "out"))
    assert builtin.keys.data_key["source"] is None  # its source is the pipeline's digest
