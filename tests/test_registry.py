"""The generic registry: registration, lookup, suggestions, scopes and entry-point plugins."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from plugin_fixture import install_broken_plugin

from robustseg import ATTACKS, DATASETS, DEFENSES, DISTANCES, MODELS
from robustseg.errors import ConfigError, DuplicateNameError, UnknownNameError
from robustseg.registry import REGISTRIES, Registry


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
    assert set(REGISTRIES) == {"models", "datasets", "attacks", "defenses", "distances"}
    for reg in (MODELS, DATASETS, ATTACKS, DEFENSES, DISTANCES):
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
