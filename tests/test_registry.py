"""The generic registry: registration, lookup, suggestions, scopes and entry-point plugins."""

from __future__ import annotations

import importlib
import inspect
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from plugin_fixture import install_broken_plugin

from robustseg import ATTACKS, CERTIFIERS, CORRUPTIONS, DATASETS, DEFENSES, DISTANCES, MODELS
from robustseg.errors import ConfigError, DuplicateNameError, UnknownNameError
from robustseg.registry import (
    LOSSES,
    REGISTRIES,
    SPEC_ATTRIBUTE,
    Registry,
    check_arguments,
)
from robustseg.registry.arguments import bool_annotation


def make_registry() -> Registry:
    return Registry("widgets", singular="widget")


def test_register_decorator_create_and_describe() -> None:
    reg = make_registry()

    @reg.register("square")
    def square(side: int = 1) -> int:
        """Area of a square.

        More text.
        """
        return side * side

    assert reg.create("square", side=4) == 16
    assert reg.get("square") is square
    assert reg.describe("square") == "Area of a square."
    assert "square" in reg
    assert "circle" not in reg
    assert 42 not in reg
    assert len(reg) == 1
    assert list(reg) == ["square"]


def test_description_is_the_first_full_sentence_never_cut() -> None:
    reg = make_registry()

    class Trades:
        """TRADES, Zhang et al. 2019, "Theoretically Principled Trade-off between
        Robustness and Accuracy", applied per pixel. More text.

        Args: none.
        """

    def no_sentence_end() -> None:
        """Two lines of one paragraph
        without a full stop"""

    reg.register("trades", obj=Trades)
    reg.register("plain", obj=no_sentence_end)
    assert reg.describe("trades") == (
        'TRADES, Zhang et al. 2019, "Theoretically Principled Trade-off between '
        'Robustness and Accuracy", applied per pixel.'
    )
    assert reg.describe("plain") == "Two lines of one paragraph without a full stop"


def test_description_attribute_wins_over_the_docstring_and_is_not_inherited() -> None:
    reg = make_registry()

    class Described:
        """The docstring's sentence."""

        description = "What robustseg list shows."

    class Child(Described):
        """The child's own sentence."""

    def factory() -> None:
        """A factory."""

    factory.description = "A factory, described."  # type: ignore[attr-defined]
    reg.register("described", obj=Described)
    reg.register("child", obj=Child)
    reg.register("factory", obj=factory)
    reg.register("given", obj=Described, description="Given at registration.")
    assert reg.describe("described") == "What robustseg list shows."
    assert reg.describe("child") == "The child's own sentence."
    assert reg.describe("factory") == "A factory, described."
    assert reg.describe("given") == "Given at registration."


def test_register_direct_and_default_name() -> None:
    reg = make_registry()

    class Circle:
        """A circle."""

    reg.register(obj=Circle, description="Round.")
    assert reg.list() == ["circle"]
    assert reg.entry("circle").description == "Round."
    assert reg.entry("circle").source == "robustseg"


def test_list_pattern_natural_sort() -> None:
    reg = make_registry()
    for name in ["b10", "b2", "b1", "tiny", "a"]:
        reg.register(name, obj=lambda: None)
    assert reg.list() == ["a", "b1", "b2", "b10", "tiny"]
    assert reg.list("b*") == ["b1", "b2", "b10"]
    assert reg.list(["a", "t*"]) == ["a", "tiny"]
    assert reg.list("zzz*") == []


def test_unknown_name_suggests_closest() -> None:
    reg = make_registry()
    reg.register("pgd", obj=lambda: None)
    reg.register("segpgd", obj=lambda: None)
    with pytest.raises(UnknownNameError, match=r"Unknown widget 'pdg'. Did you mean 'pgd'"):
        reg.get("pdg")
    with pytest.raises(UnknownNameError) as info:
        reg.get("completely-different")
    assert "pgd" in (info.value.hint or "")


def test_duplicate_is_an_error_unless_override() -> None:
    reg = make_registry()
    reg.register("x", obj=lambda: 1)
    with pytest.raises(DuplicateNameError, match="'x' is already registered"):
        reg.register("x", obj=lambda: 2)
    reg.register("x", obj=lambda: 3, override=True)
    assert reg.create("x") == 3


def test_create_checks_arguments() -> None:
    reg = make_registry()

    @reg.register("pgd")
    def pgd(eps: float = 0.01, steps: int = 10) -> tuple[float, int]:
        return eps, steps

    with pytest.raises(
        ConfigError, match=r"Unknown argument `epz` for widget 'pgd'. Did you mean `eps`"
    ):
        reg.create("pgd", epz=0.1)
    with pytest.raises(ConfigError) as info:
        reg.create("pgd", bogus=1)
    assert "eps, steps" in (info.value.hint or "")
    assert reg.create("pgd", eps=0.1) == (0.1, 10)


def test_invalid_registrations() -> None:
    reg = make_registry()
    with pytest.raises(ConfigError):
        reg.register("", obj=lambda: None)
    with pytest.raises(ConfigError, match="class or function"):
        reg.register("n", obj=3)  # type: ignore[call-overload]
    with pytest.raises(ConfigError):
        reg.get(3)  # type: ignore[arg-type]


def test_scope_restores_registry() -> None:
    reg = make_registry()
    reg.register("kept", obj=lambda: None)
    with reg.scope():
        reg.register("temporary", obj=lambda: None)
        reg.register("kept", obj=lambda: 5, override=True)
        assert "temporary" in reg
    assert "temporary" not in reg
    assert reg.create("kept") is None


def test_unregister() -> None:
    reg = make_registry()
    reg.register("gone", obj=lambda: None)
    reg.unregister("gone")
    assert "gone" not in reg
    with pytest.raises(UnknownNameError):
        reg.unregister("gone")


def test_library_registries_are_exported() -> None:
    assert set(REGISTRIES) == {
        "models", "datasets", "attacks", "attack_losses", "defenses", "distances", "corruptions",
        "certifiers",
    }  # fmt: skip
    for reg in (MODELS, DATASETS, ATTACKS, LOSSES, DEFENSES, DISTANCES, CORRUPTIONS, CERTIFIERS):
        assert reg.group == f"robustseg.{reg.kind}"


def test_import_robustseg_is_light() -> None:
    import subprocess

    code = (
        "import sys, robustseg; "
        "heavy = [m for m in ('torch', 'transformers', 'segmentation_models_pytorch', "
        "'torchattacks', 'typer') if m in sys.modules]; print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


# --------------------------------------------------------------------------- plugins
@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return install_broken_plugin(tmp_path_factory.mktemp("site"))


@pytest.fixture
def with_plugins(plugin_dir: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    monkeypatch.syspath_prepend(str(plugin_dir))
    monkeypatch.delenv("ROBUSTSEG_NO_PLUGINS", raising=False)
    monkeypatch.delenv("ROBUSTSEG_DISABLE_PLUGINS", raising=False)
    importlib.invalidate_caches()
    yield plugin_dir
    for name in [m for m in sys.modules if m.startswith("robustseg_broken_plugin")]:
        del sys.modules[name]


def fresh(kind: str) -> Registry:
    """A registry of ``kind`` with the library's built-ins but no discovery done yet."""
    return Registry(kind, singular=kind[:-1], builtins=REGISTRIES[kind]._builtin_modules)


def test_broken_plugins_are_isolated_and_reported(with_plugins: Path) -> None:
    attacks = fresh("attacks")
    names = attacks.list()
    assert "fixture-ok" in names
    assert "fixture-broken" not in names
    assert attacks.entry("fixture-ok").source == "robustseg-broken-plugin"
    assert attacks.entry("fixture-ok").version == "0.0.7"
    status = {p.name: p for p in attacks.plugins()}
    assert status["fixture-ok"].status == "loaded"
    broken = status["fixture-broken"]
    assert broken.status == "broken"
    assert broken.distribution == "robustseg-broken-plugin"
    assert broken.version == "0.0.7"
    assert "ModuleNotFoundError" in broken.error
    assert "robustseg_dependency_that_does_not_exist" in broken.error
    assert "Traceback" in broken.traceback
    with pytest.raises(UnknownNameError, match=r"fixture-broken.*is broken.*ModuleNotFoundError"):
        attacks.get("fixture-broken")

    distances = fresh("distances")
    assert "fixture-syntax" not in distances.list()
    (syntax,) = [p for p in distances.plugins() if p.name == "fixture-syntax"]
    assert syntax.status == "broken" and "SyntaxError" in syntax.error


def test_plugin_loaded_lazily_by_get(with_plugins: Path) -> None:
    attacks = fresh("attacks")
    obj = attacks.get("fixture-ok")
    assert obj.__name__ == "ZeroAttack"
    # Only the requested entry point was imported; the broken one is still pending.
    assert {p.name: p.status for p in attacks._plugins.values()}["fixture-broken"] == "pending"


def test_plugins_can_be_turned_off(with_plugins: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ROBUSTSEG_NO_PLUGINS", "1")
    attacks = fresh("attacks")
    assert "fixture-ok" not in attacks.list()
    # Still listed (so `robustseg plugins` shows what is installed), all disabled, none imported.
    assert {p.name: p.status for p in attacks.plugins()} == {
        "fixture-ok": "disabled",
        "fixture-broken": "disabled",
    }
    assert not [m for m in sys.modules if m.startswith("robustseg_broken_plugin")]


def test_single_plugin_can_be_disabled(with_plugins: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ROBUSTSEG_DISABLE_PLUGINS", "robustseg.attacks:fixture-ok")
    attacks = fresh("attacks")
    assert "fixture-ok" not in attacks.list()
    assert {p.name: p.status for p in attacks.plugins()}["fixture-ok"] == "disabled"
    with pytest.raises(UnknownNameError, match="is disabled"):
        attacks.get("fixture-ok")


# --------------------------------------------------------------------------- strict booleans
def _bool_parameters() -> list[tuple[str, str, str]]:
    """``(kind, name, parameter)`` for every boolean parameter of every registered entry
    that is created with arguments (attack losses are functions called, not created)."""
    found = []
    for kind, reg in REGISTRIES.items():
        if reg is LOSSES:
            continue
        for name in reg.list():
            try:
                params = inspect.signature(reg.get(name)).parameters.values()
            except (TypeError, ValueError):
                continue
            found += [(kind, name, p.name) for p in params if bool_annotation(p.annotation)[0]]
    return found


BOOL_PARAMETERS = _bool_parameters()


def test_every_kind_with_booleans_is_covered() -> None:
    kinds = {kind for kind, _, _ in BOOL_PARAMETERS}
    # distances take no boolean today; test_scoped_distance_booleans covers that kind.
    assert {"models", "datasets", "attacks", "defenses"} <= kinds
    assert ("datasets", "freespace-folder", "threshold") in BOOL_PARAMETERS
    assert ("datasets", "folder", "strict") in BOOL_PARAMETERS


@pytest.mark.parametrize(("kind", "name", "param"), BOOL_PARAMETERS)
@pytest.mark.parametrize("value", ["nope", "2", 2, "", [True], 0.5])
def test_non_boolean_values_are_refused(kind: str, name: str, param: str, value: object) -> None:
    reg = REGISTRIES[kind]
    with pytest.raises(ConfigError) as info:
        reg.create(name, **{param: value})
    message = str(info.value)
    assert f"{reg.singular} '{name}'" in message and f"`{param}`" in message
    assert repr(value) in message


def test_string_booleans_mean_what_they_say() -> None:
    for text, expected in [("false", False), ("no", False), ("0", False), ("off", False)]:
        data = DATASETS.create("synthetic-indoor", num_items=1, image_size=8, cache=text)
        assert data.cache is expected
        model = MODELS.create("module", num_classes=2, check_inputs=text, **_tiny("module"))
        assert model.check_inputs is expected
    for text in ("true", "Yes", "1", "ON", 1, True):
        assert DATASETS.create("synthetic-indoor", num_items=1, image_size=8, cache=text).cache


def test_attack_and_defense_booleans_are_parsed() -> None:
    attack = ATTACKS.create("pgd", eps=0.01, steps=1, targeted="no", random_start="false")
    assert attack.targeted is False and attack.random_start is False
    attack = ATTACKS.create("pgd", eps=0.01, steps=1, targeted="yes", random_start="off")
    assert attack.targeted is True and attack.random_start is False
    assert DEFENSES.create("hidden-at", detach_clean="false").detach_clean is False
    assert DEFENSES.create("hidden-at", detach_clean="on").detach_clean is True


def test_scoped_distance_booleans() -> None:
    class Flagged:
        """A distance with a boolean and an optional boolean."""

        def __init__(self, squared: bool = True, mean: bool | None = None) -> None:
            self.squared, self.mean = squared, mean

    with DISTANCES.scope():
        DISTANCES.register("flagged", obj=Flagged)
        made = DISTANCES.create("flagged", squared="no", mean="yes")
        assert made.squared is False and made.mean is True
        assert DISTANCES.create("flagged", mean=None).mean is None
        assert not hasattr(made, "_robustseg_spec")  # only models record their spec
        with pytest.raises(ConfigError, match=r"distance 'flagged'.*`squared`.*'nope'"):
            DISTANCES.create("flagged", squared="nope")
        with pytest.raises(ConfigError, match=r"`squared`.*None"):
            DISTANCES.create("flagged", squared=None)


def test_unannotated_bool_defaults_and_string_annotations() -> None:
    # This module uses `from __future__ import annotations`: every annotation is a string.
    def make(a="x", b=False, c: bool | None = None, d: bool = True, e: bool | str = "k"):  # type: ignore[no-untyped-def]
        return a, b, c, d, e

    assert bool_annotation("'bool'") == (True, False)  # a quoted annotation

    reg = make_registry()
    reg.register("make", obj=make)
    assert reg.create("make", a="no", b="yes", c="off", d="0", e="no") == (
        "no",
        True,
        False,
        False,
        "no",
    )
    with pytest.raises(ConfigError, match="`b`"):
        reg.create("make", b="maybe")
    assert bool_annotation("Optional[bool]") == (True, True)
    assert bool_annotation("list[bool]") == (False, False)


def test_check_arguments_returns_parsed_arguments() -> None:
    factory = DATASETS.get("freespace-folder")
    parsed = check_arguments(factory, {"root": "r", "threshold": "no"}, what="dataset 'x'")
    assert parsed == {"root": "r", "threshold": False}
    with pytest.raises(ConfigError, match=r"dataset 'x'.*`strict`.*'nope'"):
        check_arguments(factory, {"root": "r", "strict": "nope"}, what="dataset 'x'")


# --------------------------------------------------------------------------- creation spec
def _tiny(name: str) -> dict[str, object]:
    return dict(getattr(MODELS.get(name), "tiny_kwargs", {}))


def test_models_record_the_spec_they_were_created_from() -> None:
    model = MODELS.create("segformer", variant="tiny", num_classes=3)
    assert model._robustseg_spec == {
        "name": "segformer",
        "args": {"variant": "tiny", "num_classes": 3},
    }
    again = MODELS.create(model._robustseg_spec["name"], **model._robustseg_spec["args"])
    assert again._robustseg_spec == model._robustseg_spec
    # What ran is recorded: the parsed boolean, not the string typed.
    wrapped = MODELS.create("module", num_classes=2, check_inputs="off", **_tiny("module"))
    assert wrapped._robustseg_spec["args"]["check_inputs"] is False
    assert SPEC_ATTRIBUTE == "_robustseg_spec"
    data = DATASETS.create("synthetic-indoor", num_items=1, image_size=8)
    assert not hasattr(data, SPEC_ATTRIBUTE)


def test_a_model_from_a_checkpoint_entry_saves_without_needing_that_file(tmp_path: Path) -> None:
    from robustseg.engine import build_model, load_model, save_model

    original = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    first = save_model(original, tmp_path / "first.safetensors")
    loaded = MODELS.create("checkpoint", path=str(first))
    # The spec the checkpoint records, not "checkpoint(path=first)".
    assert loaded._robustseg_spec["name"] == "segformer"
    second = save_model(loaded, tmp_path / "second.safetensors")
    first.unlink()
    first.with_suffix(".json").unlink(missing_ok=True)
    again, _ = load_model(second)
    for (key, a), b in zip(original.state_dict().items(), again.state_dict().values(), strict=True):
        assert torch.equal(a, b), key


def test_an_entry_that_builds_on_another_records_its_own_spec() -> None:
    with MODELS.scope():

        @MODELS.register("narrowed", description="segformer tiny, head for 2 classes")
        def narrowed(num_classes: int = 2) -> object:
            return MODELS.create("segformer", variant="tiny", num_classes=num_classes + 1)

        made = MODELS.create("narrowed", num_classes=2)
        assert made._robustseg_spec == {"name": "narrowed", "args": {"num_classes": 2}}
