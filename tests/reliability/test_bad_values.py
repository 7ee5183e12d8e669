"""Bad values for every bench config key and every CLI option: one ``Error:`` line, no
traceback and, for a bench, nothing trained.

The keys and options are discovered, not listed. The keys are
:class:`~robustseg.bench.BenchConfig`'s fields (and, inside ``[train]``, TrainConfig's);
each key's bad values follow from the check its annotation declares
(``field_check(check_int, minimum=1)``: 0, -6, "3", 2.5, true, ...; :data:`TOML_BAD` has
one entry per check function). The options are the parameters of every command of the
typer app (``typer.main.get_command``); their bad values follow from the option's type
(int, float, path, flag: ``--flag=yes``), the range of the config field of the same name
(``train --lr`` is TrainConfig's ``lr``) or :data:`CLI_NUMBERS`, and for text from the
kind of text it takes (:data:`TEXT_KINDS`). A key or option added later is covered, or
:func:`test_every_option_and_key_has_bad_values` says what it lacks; :data:`CANNOT_BE_BAD`
lists the one parameter that takes any value.

A value is surely bad (the run must exit 1 with one ``Error:`` line naming the option,
key or value; a bench before training anything) or doubtful (it may also run; no
traceback either way). The first :data:`FIXED` sure values of each run every time;
hypothesis draws from the others and from generated ones (derandomised: the same ones on
every run). Every run goes through :func:`robustseg.cli.main` in-process (the real error
handler), with typer's CliRunner capturing the streams; a training that starts stops
after its first optimiser step. The bugs these tests found, and what is said now, are
:data:`CLI_REGRESSIONS` and :data:`CONFIG_REGRESSIONS`.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import math
import sys
import tempfile
import traceback
import typing
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from unittest import mock

import pytest
import typer.main
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from robustseg.bench import _config_values as bench_checks
from robustseg.bench.certify_settings import parse_certify
from robustseg.bench.config import BenchConfig
from robustseg.bench.export_settings import parse_export
from robustseg.cli.app import DEBUG_ENV, app, main
from robustseg.datasets.checkpoint_data import training_data_metadata
from robustseg.engine import build_model, save_model
from robustseg.engine import config as train_checks
from robustseg.engine.config import TrainConfig
from robustseg.engine.trainer import Trainer
from robustseg.registry import REGISTRIES
from robustseg.validation import (
    SEED_RANGE,
    check_float,
    check_int,
    check_positive_float,
    check_seed,
    check_str,
    parse_bool,
)

pytestmark = pytest.mark.timeout(300)

SETTINGS = settings(
    max_examples=5,
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=list(HealthCheck),
)
NOT_A_NAME = st.from_regex(r"\Azq[a-z0-9_-]{1,10}\Z")  # no registered name starts with "zq"
FIXED = 3  # the sure values of each option or key tried on every run; hypothesis draws more


# --------------------------------------------------------------------------- running the CLI
class _Accepted(BaseException):
    """Raised after the first training step: the value was accepted and work started."""


@dataclass
class Outcome:
    """What one in-process run of the CLI did."""

    argv: list[str]
    code: int
    output: str
    accepted: bool
    trained: bool
    crash: str | None

    def errors(self) -> list[str]:
        return [line for line in self.output.splitlines() if line.startswith("Error:")]

    def message(self) -> str:
        """The error's lines (from ``Error:`` up to its ``Hint:``)."""
        lines = self.output.splitlines()
        start = next(i for i, line in enumerate(lines) if line.startswith("Error:"))
        rest = lines[start:]
        end = next((i for i, line in enumerate(rest) if line.startswith("Hint:")), len(rest))
        return "\n".join(rest[:end])


_BUILD_COMMAND = typer.main.get_command


@functools.cache
def _click_command(typer_app: typer.Typer) -> Any:
    """The app's click command, built once: typer builds it again on every call, which is
    most of the time a refused command line takes."""
    return _BUILD_COMMAND(typer_app)


def run_cli(argv: Sequence[str]) -> Outcome:
    """Run ``robustseg ARGV`` through the real entry point and error handler (a training
    stops after its first optimiser step)."""
    state = {"trained": False}
    first_step = Trainer._step

    def one_step_only(self: Trainer, *args: Any, **kwargs: Any) -> Any:
        state["trained"] = True
        first_step(self, *args, **kwargs)
        raise _Accepted

    code, accepted, crash = 0, False, None
    with (
        mock.patch.object(typer.main, "get_command", _click_command),
        mock.patch.object(Trainer, "_step", one_step_only),
        CliRunner().isolation(env={DEBUG_ENV: None}) as (_, _, mixed),
    ):
        try:
            main(list(argv))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
        except _Accepted:
            accepted = True
        except Exception:
            crash = traceback.format_exc()
        sys.stdout.flush()
        sys.stderr.flush()
        output = mixed.getvalue().decode("utf-8", "replace")
    return Outcome(list(argv), code, output, accepted or code == 0, state["trained"], crash)


def assert_clean(outcome: Outcome) -> None:
    """No traceback; a failure is exactly one ``Error:`` line."""
    assert outcome.crash is None, f"{outcome.argv}: a traceback\n{outcome.crash}"
    assert "Traceback" not in outcome.output, f"{outcome.argv}:\n{outcome.output}"
    if not outcome.accepted:
        assert len(outcome.errors()) == 1, f"{outcome.argv}:\n{outcome.output}"


def assert_refused(outcome: Outcome, culprits: Sequence[str]) -> None:
    """Stopped with one ``Error:`` line that names one of ``culprits`` (a bench: before
    training anything)."""
    assert_clean(outcome)
    assert not outcome.accepted, f"{outcome.argv}: accepted\n{outcome.output}"
    assert outcome.code == 1, f"{outcome.argv}: exit status {outcome.code}\n{outcome.output}"
    if outcome.argv[0] == "bench":
        assert not outcome.trained, f"{outcome.argv}: training started before the error"
    message = outcome.message()
    named = [c for c in culprits if c and c in message]
    assert named, f"{outcome.argv}: the error names none of {list(culprits)}:\n{message}"


# --------------------------------------------------------------------------- the workspace
@dataclass
class Workspace:
    """Files the runs point at: a checkpoint, a bench result, bad files, fresh folders."""

    root: Path
    files: dict[str, str] = field(default_factory=dict)

    def fresh(self) -> dict[str, str]:
        """The shared files, and this run's own: ``fresh`` (a new folder), ``afile`` (a
        text file), ``binary`` (bytes that are no UTF-8) and ``binary_run`` (a folder whose
        results.json holds them); an output option may overwrite them."""
        fresh = Path(tempfile.mkdtemp(dir=self.root))
        (fresh / "afile").write_text("not a folder\n")
        (fresh / "binary.json").write_bytes(b"\xff\xfe\x00\x81")
        (fresh / "binary_run").mkdir()
        (fresh / "binary_run" / "results.json").write_bytes(b"\xff\xfe\x00\x81")
        own = {"afile": "afile", "binary": "binary.json", "binary_run": "binary_run"}
        return {
            **self.files,
            "fresh": str(fresh),
            **{key: str(fresh / name) for key, name in own.items()},
        }


#: The tiny bench grid every bench run starts from (a bad key replaces its value).
BASE_CONFIG: dict[str, Any] = {
    "image_size": 32,
    "max_train_items": 4,
    "max_test_items": 2,
    "epochs": 1,
    "eps": [0, 0.01],
    "models": [{"name": "segformer", "args": {"variant": "tiny"}}],
    "defenses": ["none"],
    "attacks": [{"name": "pgd", "args": {"steps": 1}}],
    "eval_batch_size": 2,
    "device": "cpu",
    "dataset_args": {"num_items": 4},
    "train": {"batch_size": 2, "steps_per_epoch": 1},
}


def toml_value(value: Any) -> str:
    """``value`` as a TOML value (inline tables and arrays, NaN and infinities)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, str):  # JSON's escapes but \x7f, and no surrogate pairs
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, int | float):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        items = ", ".join(f"{json.dumps(str(k))} = {toml_value(v)}" for k, v in value.items())
        return "{ " + items + " }"
    raise TypeError(f"no TOML for {value!r}")


def write_config(path: Path, config: dict[str, Any]) -> Path:
    path.write_text("".join(f"{k} = {toml_value(v)}\n" for k, v in config.items()))
    return path


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    root = tmp_path_factory.mktemp("bad-values")
    config = write_config(root / "base.toml", {"out": str(root / "bench"), **BASE_CONFIG})
    no_data_args = {k: v for k, v in BASE_CONFIG.items() if k != "dataset_args"}
    files_toml = write_config(root / "files.toml", {"out": str(root / "bench"), **no_data_args})
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)  # as trained
    data = training_data_metadata("synthetic-indoor", {"image_size": 32, "num_items": 4})
    checkpoint = save_model(model, root / "run" / "best.safetensors", metadata=data)
    merged = run_cli(["bench", str(config), f"--out={root / 'results'}", "--merge"])
    assert merged.code == 0 and (root / "results" / "results.json").is_file(), merged.output
    files = {
        "base_toml": str(config),
        "files_toml": str(files_toml),
        "checkpoint": str(checkpoint),
        "results": str(root / "results"),
    }
    return Workspace(root, files)


# --------------------------------------------------------------------------- CLI parameters
@dataclass(frozen=True)
class Param:
    """One parameter of one command, as the click tree declares it."""

    command: str  # "" for the root
    name: str
    option: str | None  # "--lr"; None for a positional argument
    annotation: Any
    is_flag: bool
    minimum: Any

    @property
    def id(self) -> str:
        return f"{self.command or 'robustseg'} {self.option or self.name}"

    @property
    def culprits(self) -> list[str]:
        """What an error about this parameter names: the option, its dest, its words."""
        return [self.option or self.name, self.name, self.name.replace("_", " ")]


def cli_params() -> list[Param]:
    """Every parameter of every command of the app (help options are not parameters)."""
    root = _BUILD_COMMAND(app)
    commands = {"": root, **getattr(root, "commands", {})}
    found = []
    for command, cmd in commands.items():
        for p in cmd.params:
            longs = [o for o in p.opts if o.startswith("--")]
            option = (longs or p.opts)[0] if p.param_type_name == "option" else None
            annotation = p.type_descriptor.annotation
            if typing.get_origin(annotation) is list:
                (annotation,) = typing.get_args(annotation)
            found.append(
                Param(command, p.name, option, annotation, bool(getattr(p, "is_flag", False)),
                      getattr(p, "min", None))
            )  # fmt: skip
    return found


@dataclass(frozen=True)
class Ref:
    """A workspace file in a value (``Ref("afile", "/sub")``: a path under a regular file)."""

    key: str
    suffix: str = ""

    def resolve(self, files: dict[str, str]) -> str:
        return files[self.key] + self.suffix


def resolve(value: Any, files: dict[str, str]) -> Any:
    """``value`` with every :class:`Ref` in it replaced by its path."""
    if isinstance(value, Ref):
        return value.resolve(files)
    if isinstance(value, list):
        return [resolve(v, files) for v in value]
    if isinstance(value, dict):
        return {k: resolve(v, files) for k, v in value.items()}
    return value


@dataclass(frozen=True)
class Command:
    """A valid, cheap run of one command; ``{name}`` tokens are its positional arguments."""

    argv: tuple[str, ...]
    arguments: dict[str, str | None] = field(default_factory=dict)


TINY_DATA = ("--dataset-arg=num_items=4", "--dataset-arg=image_size=32")
COMMANDS: dict[str, Command] = {
    "": Command(("list", "models")),
    "list": Command(("list", "{kind}", "{pattern}"), {"kind": "models", "pattern": "*"}),
    "plugins": Command(("plugins",)),
    "bench": Command(
        ("bench", "{config}", "--out={fresh}/bench", "--no-progress"),
        {"config": "{base_toml}"},
    ),
    "show": Command(("show", "{directory}", "{other}"), {"directory": "{results}", "other": None}),
    "report": Command(("report", "{directory}", "--gallery=0"), {"directory": "{results}"}),
    "train": Command(
        ("train", "--out={fresh}/train", "--model-arg=variant=tiny", "--epochs=1",
         "--batch-size=2", "--steps-per-epoch=1", "--no-progress", *TINY_DATA)
    ),
    "eval": Command(
        ("eval", "--checkpoint={checkpoint}", "--max-images=1", "--eps=0,0.01", "--steps=1",
         "--batch-size=1", "--out={fresh}/eval.json", "--no-progress")
    ),
    "attack": Command(
        ("attack", "--out={fresh}/attack", "--model-arg=variant=tiny", "--num-images=1",
         "--batch-size=1", "--steps=1", "--fit-images=1", "--no-progress", *TINY_DATA)
    ),
    "certify": Command(
        ("certify", "--out={fresh}/certify", "--model-arg=variant=tiny", "--num-images=1",
         "--n0=2", "--n=20", "--batch-size=8", "--radius=0", *TINY_DATA)
    ),
    "export": Command(
        ("export", "--checkpoint={checkpoint}", "--out={fresh}/model.onnx", "--image-size=32")
    ),
}  # fmt: skip


@dataclass(frozen=True)
class Context:
    """What an option needs to act: arguments added to (or dropped from) the valid run."""

    add: tuple[str, ...] = ()
    drop: tuple[str, ...] = ()
    arguments: dict[str, str] = field(default_factory=dict)


_FILES = Context(("--dataset=freespace-folder",), ("--dataset-arg=num_items=4",))
#: Options that act only beside others (synthetic-indoor reads no files: freespace-folder
#: checks a data root).
CONTEXT: dict[tuple[str, str], Context] = {
    ("train", "attack"): Context(("--defense=at", "--attack-arg=steps=1")),
    ("train", "attack_arg"): Context(("--defense=at",)),
    ("attack", "fitted"): Context(("--attack=universal",)),
    ("attack", "fit_split"): Context(("--attack=universal",)),
    ("attack", "fit_images"): Context(("--attack=universal",)),
    ("train", "data_root"): _FILES,
    ("attack", "data_root"): _FILES,
    ("eval", "data_root"): _FILES,
    ("certify", "data_root"): _FILES,
    ("bench", "data_root"): Context(_FILES.add, arguments={"config": "{files_toml}"}),
    # export: the calibration options act only with a static INT8 copy
    ("export", "int8_out"): Context(("--int8=dynamic",)),
    ("export", "calibration"): Context(("--int8=static",)),
    ("export", "dataset_arg"): Context(("--int8=static", "--calibration=synthetic-indoor")),
    ("export", "data_root"): Context(("--int8=static", "--calibration=freespace-folder")),
    ("export", "num_calibration"): Context(
        ("--int8=static", "--calibration=synthetic-indoor", *TINY_DATA)
    ),
}

#: Parameters that take no bad value, and why.
CANNOT_BE_BAD = {
    ("list", "pattern"): "any text is an fnmatch pattern; one matching nothing lists no rows",
}


def cli_argv(param: Param, value: str, files: dict[str, str], *, context: bool = True) -> list[str]:
    """The command's valid run (and the option's :data:`CONTEXT`) with ``param`` set to
    ``value`` (given as ``--option=value``)."""
    command = COMMANDS[param.command]
    needs = CONTEXT.get((param.command, param.name), Context()) if context else Context()
    arguments = {**command.arguments, **needs.arguments}
    arguments = {k: v if v is None else v.format(**files) for k, v in arguments.items()}
    extra = [token.format(**files) for token in needs.add]
    if param.option is None:
        arguments[param.name] = value
    else:
        extra.append(f"{param.option}={value}")
    argv: list[str] = []
    for token in command.argv:
        name = token.strip("{}")
        if token in needs.drop:
            continue
        if token.startswith("{") and name in arguments:
            if arguments[name] is not None:
                argv.append(str(arguments[name]))
        else:
            argv.append(token.format(**files))
    return [*extra, *argv] if param.command == "" else [*argv, *extra]  # the last one wins


# --------------------------------------------------------------------------- declared checks
@dataclass(frozen=True)
class Check:
    """The check a config field declares (``field_check(check, **options)``)."""

    name: str
    check: Callable[..., Any]
    options: dict[str, Any]
    optional: bool = False


def declared_checks(cls: type) -> dict[str, Check]:
    """Every field of a pydantic config dataclass with the check its annotation declares."""
    hints = typing.get_type_hints(cls, include_extras=True)
    found = {}
    for f in dataclasses.fields(cls):
        (validator,) = [m for m in getattr(hints[f.name], "__metadata__", ()) if hasattr(m, "func")]
        captured = inspect.getclosurevars(validator.func).nonlocals
        found[f.name] = Check(f.name, captured["check"], captured["options"], captured["optional"])
    return found


BENCH_KEYS = declared_checks(BenchConfig)
TRAIN_KEYS = declared_checks(TrainConfig)
_COUNTS = ("batch_size", "max_images", "num_images", "fit_images", "steps", "workers", "n0", "n")
#: Numeric CLI options that no config field of their command describes.
CLI_NUMBERS = {
    **{n: Check(n, check_int, {"minimum": 1}) for n in _COUNTS},
    "seed": Check("seed", check_seed, {}),  # an attack's or a fresh model's: torch's range
    "eps": Check("eps", check_float, {"low": 0.0, "high": 1.0}),
    "sigma": Check("sigma", check_positive_float, {}),
    "alpha": Check("alpha", check_float, {"low": 0.0, "high": 1.0}),  # (0, 1) in fact
    "radius": Check("radius", check_float, {"low": 0.0}),
}
#: Where a command's option means something else than the config field of its name.
CLI_OVERRIDES = {("train", "patience"): Check("patience", check_int, {"minimum": 0})}  # 0: off
CONFIGS_OF = {"train": (TRAIN_KEYS, BENCH_KEYS), "bench": (BENCH_KEYS,)}


def option_check(param: Param) -> Check | None:
    """The check behind a CLI option: an override, the command's config field, a known
    CLI-only range, or click's own ``min``."""
    if (param.command, param.name) in CLI_OVERRIDES:
        return CLI_OVERRIDES[(param.command, param.name)]
    for fields in CONFIGS_OF.get(param.command, ()):
        if param.name in fields:
            return fields[param.name]
    if param.name in CLI_NUMBERS:
        return CLI_NUMBERS[param.name]
    if param.minimum is not None:
        return Check(param.name, check_int, {"minimum": param.minimum})
    return None


# --------------------------------------------------------------------------- bad numbers
NAN, INF = float("nan"), float("inf")


def below(bound: float) -> st.SearchStrategy[float]:
    """Floats under ``bound`` (not -0.0 under 0.0: it compares equal)."""
    return st.floats(max_value=bound, exclude_max=True).filter(lambda v: v < bound)


def above(bound: float) -> st.SearchStrategy[float]:
    """Floats over ``bound``."""
    return st.floats(min_value=bound, exclude_min=True).filter(lambda v: v > bound)


def bad_numbers(check: Check) -> tuple[list[Any], st.SearchStrategy[Any] | None]:
    """Numbers a numeric check refuses: fixed ones and a strategy (``None``: no range)."""
    options = check.options
    if check.check is check_seed:
        low = max(options.get("minimum", SEED_RANGE[0]), SEED_RANGE[0])
        fixed = [2**64, 10**30, low - 1]
        return fixed, st.integers(min_value=2**64) | st.integers(max_value=low - 1)
    if check.check is check_int:
        if options.get("minimum") is None:
            return [], None
        low = options["minimum"]
        return [low - 1, low - 7], st.integers(max_value=low - 1)
    if check.check is check_positive_float:
        return [0.0, -1.0, NAN, INF, -INF], st.floats(max_value=0.0) | st.just(NAN)
    if check.check is check_float:
        low, high = options.get("low"), options.get("high")
        fixed = [NAN, INF, -INF] + ([low - 0.5] if low is not None else [])
        fixed += [high + 0.5] if high is not None else []
        outside = [st.just(NAN)]
        outside += [below(low)] if low is not None else []
        outside += [above(high)] if high is not None else []
        return fixed, st.one_of(outside)
    if check.check is bench_checks.parse_val_fraction:
        outside = st.floats(min_value=1.0) | below(0.0)
        return [1.0, 1.5, -0.1, NAN, INF], outside | st.just(NAN)
    return [], None


# --------------------------------------------------------------------------- bad CLI values
@dataclass
class Bad:
    """A parameter's bad values: ``sure`` ones must be refused, ``maybe`` ones may also run;
    ``generated`` draws further sure ones."""

    sure: list[Any]
    generated: st.SearchStrategy[Any] | None = None
    maybe: list[Any] = field(default_factory=list)

    def fixed(self) -> list[Any]:
        """The sure values every run tries (the first ones)."""
        return self.sure[:FIXED]

    def drawn(self) -> st.SearchStrategy[Any] | None:
        """What hypothesis draws from: the further fixed values and the generated ones."""
        parts = [st.sampled_from(self.sure[FIXED:])] if self.sure[FIXED:] else []
        parts += [self.generated] if self.generated is not None else []
        return st.one_of(parts) if parts else None


def interleave(first: Sequence[Any], second: Sequence[Any]) -> list[Any]:
    """``a0, b0, a1, b1, ...`` then the rest of the longer one (the first ones run always)."""
    merged = [v for pair in zip(first, second, strict=False) for v in pair]
    longest = first if len(first) > len(second) else second
    return merged + list(longest[min(len(first), len(second)) :])


def _parses(text: str, kind: type) -> bool:
    try:
        kind(text)
    except ValueError:
        return False
    return True


WORDS = st.text(alphabet="abcdefghijklmnopqrstuvwxyzXYZ_-.,:/ ", min_size=1, max_size=12)


def not_a_number(kind: type) -> st.SearchStrategy[str]:
    """Text with a letter that neither ``int`` nor ``float`` (for floats) reads."""
    return WORDS.filter(lambda s: any(c.isalpha() for c in s) and not _parses(s, kind))


def number_text(value: float) -> str:
    return repr(value) if isinstance(value, float) else str(value)


def numeric_bad(param: Param) -> Bad:
    """An int or float option: text that is no number, and numbers out of its range."""
    kind = param.annotation
    text = ["abc", "1.5", "", "16x", "nan", "1e3"] if kind is int else ["abc", "", "1,5", "0.1.2"]
    check = option_check(param)
    fixed, numbers = bad_numbers(check) if check is not None else ([], None)
    generated = not_a_number(kind)
    if numbers is not None:
        generated = generated | numbers.map(number_text)
    return Bad(interleave(list(map(number_text, fixed)), text), generated)


def _names() -> Bad:
    """A registry name, split name or target (``""`` may mean the default: not bad)."""
    return Bad(["zqbogus", "16x"], NOT_A_NAME)


def _components(valid: str) -> Bad:
    sure = ["zqbogus", ",", "", f"{valid},zqbogus", f"{valid},{valid}"]
    return Bad(sure, NOT_A_NAME | NOT_A_NAME.map(lambda n: f"{valid},{n}"))


def _float_list(low: float, high: float, *, open_bounds: bool) -> Bad:
    """Comma-separated floats in ``[low, high]`` (``(low, high)`` with ``open_bounds``)."""
    outside = below(low) | above(high) | st.just(NAN)
    if open_bounds:
        outside = outside | st.sampled_from([low, high])
    lists = st.lists(outside, min_size=1, max_size=3).map(lambda v: ",".join(map(repr, v)))
    return Bad(["16x", "nan", "-0.5", "2", f"{high / 2},1.5", "inf", "0;0.1"], lists)


def _assignments(*extra: str) -> Bad:
    sure = ["novalue", "=3", " =x", "", "zqkey=1", *extra]
    values = st.sampled_from(["1", "-1", "x", "[1]", '{"a": 1}', "true", ""])
    keyed = st.tuples(NOT_A_NAME, values).map(lambda kv: f"{kv[0]}={kv[1]}")
    return Bad(sure, keyed | NOT_A_NAME)


_SIDES = st.integers(min_value=10**5, max_value=10**12)  # fails fast even unchecked
#: What each text option takes, by its name (every text option must be here).
TEXT_KINDS: dict[str, Bad] = {
    **{n: _names() for n in ("dataset", "model", "defense", "attack", "kind", "target")},
    **{n: _names() for n in ("split", "train_split", "val_split", "fit_split")},
    "models": _components("segformer"),
    "defenses": _components("none"),
    "attacks": _components("pgd"),
    "corruptions": Bad(["zqbogus", "common,zqbogus", "3"], NOT_A_NAME),
    "eps": _float_list(0.0, 1.0, open_bounds=False),
    "patch_areas": _float_list(0.0, 1.0, open_bounds=True),
    "severities": Bad(
        ["0", "6", "16x", "2.5", "", "1,9"],
        (st.integers(max_value=0) | st.integers(min_value=6)).map(str),
    ),
    "image_size": Bad(
        ["16x", "100000", "0", "x64", "-3", "48x0", "1x2x3", "big", "4.5", "", "64x100000"],
        _SIDES.map(str) | _SIDES.map(lambda s: f"32x{s}") | st.integers(max_value=0).map(str),
        ["16", "native"],  # too small for SegFormer, but not for every model
    ),
    "device": Bad(["tpu", "cuda:x", "cuda:-1", "", "gpu"], NOT_A_NAME, ["cuda:99"]),
    "max_memory": Bad(
        ["16x", "0", "-1", "4XB", "", "GiB", "nan", "-4GiB"],
        NOT_A_NAME | st.integers(max_value=0).map(str),
    ),
    "sliding_window": Bad(
        ["16x", "0", "8,0", "a,b", "1,2,3", "-8", "0x8"],
        st.integers(max_value=0).map(str) | NOT_A_NAME,
    ),
    "shard": Bad(
        ["16x", "2/2", "-1/2", "0/0", "1", "", "a/b", "3/2"],
        st.tuples(st.integers(0, 9), st.integers(0, 9))
        .filter(lambda ic: ic[0] >= ic[1])
        .map(lambda ic: f"{ic[0]}/{ic[1]}"),
    ),
    "dataset_arg": _assignments(
        "num_items=0", "num_items=-1", "image_size=0", "image_size=100000", "augment=maybe"
    ),
    "model_arg": _assignments("variant=zqhuge", "num_classes=0", "num_classes=3"),
    "defense_arg": _assignments(),
    "attack_arg": _assignments("eps=2", "steps=0", "norm=l3"),
    "freeze": Bad(["no.such.layer", "encoder.stage1,encoder.stage1"], NOT_A_NAME),
    "correction": Bad(["zqbogus", "", "HOLM"], NOT_A_NAME),
    "data_root": Bad([Ref("fresh", "/missing"), Ref("afile"), Ref("afile", "/sub")], None),
    # export: the input convention, the exporter, the INT8 copy and its calibration set
    "training": Bad(["zq/bogus", "segformer/none", ""], NOT_A_NAME),
    "input_range": Bad(["0-2", "255", ""], NOT_A_NAME),
    "channels": Bad(["rbg", "rgba", ""], NOT_A_NAME),
    "layout": Bad(["nhcw", "chw", ""], NOT_A_NAME),
    "exporter": Bad(["zqbogus", "onnx", ""], NOT_A_NAME),
    "int8": Bad(["int4", "zqbogus", ""], NOT_A_NAME),
    "calibration": _names(),
}
PATH_BAD = Bad(
    [Ref("afile", "/sub")],  # a regular file used as a folder: neither readable nor writable
    None,
    [Ref("fresh"), Ref("binary")],  # a folder, a file of bytes that are no text
)


def choice_bad(check: Check) -> Bad:
    """A text field of a few choices (TrainConfig's optimizer, schedule)."""
    choices = list(check.options["choices"])
    return Bad(["zqbogus", "", choices[0].upper()], NOT_A_NAME)


def cli_bad(param: Param) -> Bad | None:
    """The bad values of one CLI parameter (``None``: the test cannot make any)."""
    if param.is_flag:
        return Bad(["yes", "0"])  # given as --flag=yes: a flag takes no value
    if param.annotation in (int, float):
        return numeric_bad(param)
    if param.annotation is Path:
        return PATH_BAD
    check = option_check(param)
    if check is not None and check.check is train_checks._check_choice:
        return choice_bad(check)
    return TEXT_KINDS.get(param.name)


PARAMS = [p for p in cli_params() if (p.command, p.name) not in CANNOT_BE_BAD]


def culprits_of(param: Param, value: Any) -> list[str]:
    """What an error about ``value`` of ``param`` may name: the option, the value, a part."""
    text = str(value)
    parts = [text, text.strip(), text.partition("=")[0], *text.split(","), *text.split("x")]
    return [*param.culprits, *(p for p in parts if len(p.strip()) >= 2)]


def check_cli_value(workspace: Workspace, param: Param, value: Any, *, sure: bool) -> None:
    files = workspace.fresh()
    value = resolve(value, files)
    outcome = run_cli(cli_argv(param, value, files))
    if sure:
        assert_refused(outcome, culprits_of(param, value))
    else:
        assert_clean(outcome)


# --------------------------------------------------------------------------- bad TOML values
WRONG_TYPES: list[Any] = ["3", 2.5, True, [1], {"k": 1}]
ANY_TEXT = st.text(max_size=8)
NOT_INTS = ANY_TEXT | st.floats() | st.booleans() | st.lists(st.integers(), max_size=2)


def _int_bad(check: Check) -> Bad:
    fixed, numbers = bad_numbers(check)
    return Bad(interleave(fixed, WRONG_TYPES), NOT_INTS if numbers is None else numbers | NOT_INTS)


def _float_bad(check: Check) -> Bad:
    fixed, numbers = bad_numbers(check)
    wrong = st.booleans() | ANY_TEXT | st.lists(st.floats(), max_size=2)
    sure = interleave(fixed, ["0.1", True, [0.1], {"k": 1}])
    return Bad(sure, wrong if numbers is None else numbers | wrong)


def _str_bad(check: Check) -> Bad:
    empty = [] if check.options.get("empty") else [""]
    wrong = st.integers() | st.floats() | st.booleans() | st.lists(ANY_TEXT, max_size=2)
    return Bad([*empty, 3, 2.5, True, ["a"], {"k": 1}], wrong, ["zqbogus"])


def _bool_bad(check: Check) -> Bad:
    words = {"true", "1", "yes", "on", "false", "0", "no", "off"}
    text = ANY_TEXT.filter(lambda s: s.strip().lower() not in words)
    numbers = st.integers().filter(lambda n: n not in (0, 1)) | st.floats()
    return Bad(["nope", "", 2, -1, 0.5, [True], {"k": 1}], text | numbers)


def _table_bad(check: Check) -> Bad:
    unknown = st.dictionaries(NOT_A_NAME, st.integers(), min_size=1, max_size=2)
    return Bad([{"zqkey": 1}, 3, "x", [1], True], unknown | st.integers() | ANY_TEXT)


def _train_bad(check: Check) -> Bad:
    """``[train]``: not a table, an unknown key, or a bad value of a TrainConfig field."""
    sure: list[Any] = [{"zqkey": 1}, 3, "x", [1]]
    for name, field_check in TRAIN_KEYS.items():
        sure += [{name: v} for v in toml_bad(field_check).sure[:2]]
    drawn = st.sampled_from(sorted(TRAIN_KEYS)).flatmap(
        lambda n: _strategy(toml_bad(TRAIN_KEYS[n])).map(lambda v: {n: v})
    )
    return Bad(sure, drawn)


def _components_bad(check: Check) -> Bad:
    valid = BASE_CONFIG[check.name][0]
    valid = valid["name"] if isinstance(valid, dict) else valid
    sure: list[Any] = [["zqbogus"], [], 3, True, [3], [{"args": {}}], [{"name": 3}], "zqbogus"]
    sure += [[{"name": valid, "zqkey": 1}], [{"name": valid, "args": 3}], [valid, valid]]
    sure += [[{"name": valid, "args": {"zqkey": 1}}], [{"name": valid, "sweep": {"x": []}}]]
    if check.name == "models":  # the dataset fixes the classes
        sure += [[{"name": valid, "args": {"num_classes": 3}}]]
    return Bad(sure, st.lists(NOT_A_NAME, min_size=1, max_size=2) | NOT_A_NAME | st.integers())


def _numbers_bad(*fixed: Any, outside: st.SearchStrategy[Any]) -> Callable[[Check], Bad]:
    lists = st.lists(outside, min_size=1, max_size=3)
    return lambda check: Bad(
        [*fixed, {"k": 1}, ["a"], [True]], lists | st.lists(ANY_TEXT, min_size=1)
    )


_OUTSIDE_UNIT = below(0.0) | above(1.0)


def _certify_bad(check: Check) -> Bad:
    """``certify``: not a table, an unknown key, or a bad value of one of its keys."""
    sure: list[Any] = [{"zqkey": 1}, {"sigma": 0}, 3, "x", {"n0": 0}, {"n": 2.5}, {"alpha": 1}]
    sure += [{"alpha": 0}, {"radii": [-1]}, {"radii": []}, {"sigma": NAN}, {"seed": 1}]
    sure += [{"correction": "zqbogus"}, {"sigma": [0.25, -0.5]}, {"radii": [INF]}]
    values = {
        "sigma": st.floats(max_value=0.0) | st.just(NAN),
        "n0": st.integers(max_value=0) | st.floats(),
        "n": st.integers(max_value=0) | ANY_TEXT,
        "alpha": st.floats(min_value=1.0) | st.floats(max_value=0.0),
        "radii": st.lists(below(0.0), min_size=1, max_size=2),
        "correction": NOT_A_NAME,
    }
    keyed = st.sampled_from(sorted(values)).flatmap(lambda k: values[k].map(lambda v: {k: v}))
    return Bad(sure, keyed | st.dictionaries(NOT_A_NAME, st.integers(), min_size=1, max_size=1))


def _export_bad(check: Check) -> Bad:
    """``export``: not a bool or table, an unknown key, or a bad value of one of its keys."""
    sure: list[Any] = [3, "yes", [], {"zqkey": 1}, {"opst": 17}, {"opset": 0}, {"opset": "17"}]
    sure += [{"int8": "int4"}, {"int8": True}, {"input_range": "0-2"}, {"channels": "rbg"}]
    sure += [{"layout": "chw"}, {"exporter": "onnx"}, {"dynamic": "maybe"}, {"tolerance": -1}]
    return Bad(sure, st.integers() | NOT_A_NAME | st.builds(dict, opset=st.integers(max_value=6)))


TOML_BAD: dict[Callable[..., Any], Callable[[Check], Bad]] = {
    check_int: _int_bad,
    check_seed: _int_bad,
    check_positive_float: _float_bad,
    check_float: _float_bad,
    bench_checks.parse_val_fraction: _float_bad,
    check_str: _str_bad,
    parse_bool: _bool_bad,
    bench_checks.parse_out: lambda c: Bad(
        [Ref("afile", "/sub"), 3, True, [], {"k": 1}, ""], st.integers() | st.floats()
    ),
    bench_checks.parse_table: _table_bad,
    bench_checks.parse_train: _train_bad,
    parse_certify: _certify_bad,
    parse_export: _export_bad,
    bench_checks.parse_components: _components_bad,
    bench_checks.parse_image_size: lambda c: Bad(
        [15, "16x", 4097, 0, 32.5, True, [16], [16, 16, 16], [0, 32], [32, 100000], {"k": 1}],
        st.integers(max_value=15) | st.integers(min_value=4097) | st.floats() | NOT_A_NAME,
    ),
    bench_checks.parse_eps: _numbers_bad(
        [], [-0.1], [2], [NAN], [INF], "zq", INF, outside=_OUTSIDE_UNIT | st.just(NAN)
    ),
    bench_checks.parse_patch_areas: _numbers_bad(
        [0],
        [1],
        [-0.5],
        [NAN],
        "0.1",
        1.5,
        outside=_OUTSIDE_UNIT | st.sampled_from([0.0, 1.0, NAN]),
    ),
    bench_checks.parse_severities: _numbers_bad(
        [0], [6], [], [2.5], "1,2", outside=st.integers(max_value=0) | st.integers(min_value=6)
    ),
    bench_checks.parse_corruptions: lambda c: Bad(
        [3, [3], {"k": 1}, ["zqbogus"], True], st.lists(NOT_A_NAME, min_size=1, max_size=2)
    ),
    bench_checks.parse_max_memory: lambda c: Bad(
        [0, -1, 2.5, True, [1], {"k": 1}, "16x", "", "4XB", "-4GiB"],
        st.integers(max_value=0) | st.floats() | NOT_A_NAME,
    ),
    train_checks._check_choice: lambda c: Bad(
        [3, "", "zqbogus", True, [c.options["choices"][0]]], NOT_A_NAME | st.integers()
    ),
    train_checks._check_names: lambda c: Bad(
        [3, [3], [""], ["a", "a"], {"k": 1}, True, ["no.such.layer"]],
        st.lists(NOT_A_NAME, min_size=1, max_size=2) | st.integers(),
    ),
}


def toml_bad(check: Check) -> Bad:
    return TOML_BAD[check.check](check)


def _strategy(bad: Bad) -> st.SearchStrategy[Any]:
    return bad.generated if bad.generated is not None else st.sampled_from(bad.sure)


def leaves(value: Any) -> Iterator[str]:
    """The keys and scalars inside a value, as text."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield str(k)
            yield from leaves(v)
    elif isinstance(value, list):
        for v in value:
            yield from leaves(v)
    else:
        yield str(value)


def check_config_value(
    workspace: Workspace, key: str, value: Any, *, sure: bool, says: str | None = None
) -> None:
    """A bench config of the tiny grid with ``key = value``: refused before training (an
    error that ``says`` so, if given)."""
    files = workspace.fresh()
    value = resolve(value, files)
    config = {"out": f"{files['fresh']}/out", **BASE_CONFIG, key: value}
    path = write_config(Path(files["fresh"]) / "bench.toml", config)
    outcome = run_cli(["bench", str(path), "--no-progress"])
    if sure:
        culprits = [key, key.rstrip("s"), *(s for s in leaves(value) if len(s) >= 2)]
        assert_refused(outcome, [says] if says else culprits)
    else:
        assert_clean(outcome)


# --------------------------------------------------------------------------- coverage
def test_every_option_and_key_has_bad_values() -> None:
    discovered = {(p.command, p.name) for p in cli_params()}
    assert set(CANNOT_BE_BAD) <= discovered, "CANNOT_BE_BAD names a parameter that is gone"
    assert {p.command for p in cli_params()} == set(COMMANDS), "give each command a valid run"
    lacking = [p.id for p in PARAMS if cli_bad(p) is None]
    assert lacking == [], f"add these text options to TEXT_KINDS: {lacking}"
    assert all(cli_bad(p).sure for p in PARAMS)
    for keys in (BENCH_KEYS, TRAIN_KEYS):
        unknown = {k: c.check.__name__ for k, c in keys.items() if c.check not in TOML_BAD}
        assert unknown == {}, f"add the bad values of these checks to TOML_BAD: {unknown}"
        assert all(toml_bad(c).sure for c in keys.values())
    names = [n for registry in REGISTRIES.values() for n in registry.list()]
    assert not [n for n in names if n.startswith("zq")], "NOT_A_NAME must name nothing"


# --------------------------------------------------------------------------- CLI options
def _cli_cases(kind: str) -> list[Any]:
    return [
        pytest.param(p, v, id=f"{p.id}={v}")
        for p in PARAMS
        if cli_bad(p) is not None  # else the coverage test says what is missing
        for v in (cli_bad(p).fixed() if kind == "sure" else cli_bad(p).maybe)
    ]


@pytest.mark.parametrize(("param", "value"), _cli_cases("sure"))
def test_bad_cli_value_is_one_error_line(workspace: Workspace, param: Param, value: Any) -> None:
    check_cli_value(workspace, param, value, sure=True)


@pytest.mark.parametrize(("param", "value"), _cli_cases("maybe"))
def test_doubtful_cli_value_runs_or_is_one_error_line(
    workspace: Workspace, param: Param, value: Any
) -> None:
    check_cli_value(workspace, param, value, sure=False)


@pytest.mark.parametrize(
    "param",
    [pytest.param(p, id=p.id) for p in PARAMS if (cli_bad(p) or Bad([])).drawn() is not None],
)
@SETTINGS
@given(data=st.data())
def test_random_bad_cli_values(workspace: Workspace, param: Param, data: st.DataObject) -> None:
    value = data.draw(cli_bad(param).drawn(), label=param.id)
    check_cli_value(workspace, param, value, sure=True)


# --------------------------------------------------------------------------- bench config keys
def _config_cases(kind: str) -> list[Any]:
    return [
        pytest.param(key, v, id=f"{key}={v!r}")
        for key, check in BENCH_KEYS.items()
        if check.check in TOML_BAD  # else the coverage test says what is missing
        for v in (toml_bad(check).fixed() if kind == "sure" else toml_bad(check).maybe)
    ]


@pytest.mark.parametrize(("key", "value"), _config_cases("sure"))
def test_bad_config_value_fails_before_training(workspace: Workspace, key: str, value: Any) -> None:
    check_config_value(workspace, key, value, sure=True)


@pytest.mark.parametrize(("key", "value"), _config_cases("maybe"))
def test_doubtful_config_value_runs_or_is_one_error_line(
    workspace: Workspace, key: str, value: Any
) -> None:
    check_config_value(workspace, key, value, sure=False)


@pytest.mark.parametrize("key", sorted(k for k, c in BENCH_KEYS.items() if c.check in TOML_BAD))
@SETTINGS
@given(data=st.data())
def test_random_bad_config_values(workspace: Workspace, key: str, data: st.DataObject) -> None:
    value = data.draw(toml_bad(BENCH_KEYS[key]).drawn(), label=key)
    check_config_value(workspace, key, value, sure=True)


# --------------------------------------------------------------------------- what was fixed
#: Bad CLI values that gave a traceback or were accepted: (command, parameter, value, what
#: the one error line says now).
CLI_REGRESSIONS = [
    # torch.manual_seed: "ValueError: Overflow when unpacking long long"
    ("train", "seed", str(10**26), "(a 64-bit seed)"),
    ("attack", "seed", str(10**26), "(a 64-bit seed)"),
    # numpy: "MemoryError: Unable to allocate 37.3 GiB" rendering the first image
    ("train", "image_size", "100000", "to hold sides <= 4096"),
    ("eval", "dataset_arg", "image_size=100000", "to hold sides <= 4096"),
    # SegFormer: "RuntimeError: ... Kernel size can't be greater than actual input size"
    ("train", "image_size", "16", "at least 29x29 pixels for SegFormer"),
    ("eval", "image_size", "24", "at least 29x29 pixels for SegFormer"),
    ("attack", "image_size", "16", "at least 29x29 pixels for SegFormer"),
    # the model was built first (a huge count exhausted the memory), then refused
    ("train", "model_arg", "num_classes=3", "`--model-arg num_classes` to be the dataset's"),
    ("attack", "model_arg", "num_classes=3", "`--model-arg num_classes` to be the dataset's"),
    # accepted silently: the dataset has its own validation split
    ("train", "val_fraction", "1.5", "`--val-fraction` to be a float in [0, 1)"),
    # accepted silently: the defense `none` ignores its training attack
    ("train", "attack", "zqbogus", "--defense 'none' uses no attack"),
    ("train", "attack_arg", "steps=0", "--defense 'none' uses no attack"),
    # json: "UnicodeDecodeError: 'utf-8' codec can't decode byte 0xff"
    ("show", "directory", Ref("binary_run"), "Cannot read bench results"),
    ("report", "directory", Ref("binary_run"), "Cannot read bench results"),
]
#: Bench config values that gave a traceback: (key, value, what the error says now).
CONFIG_REGRESSIONS = [
    # "TypeError: build_model() got multiple values for keyword argument 'num_classes'"
    (
        "models",
        [{"name": "segformer", "args": {"variant": "tiny", "num_classes": 3}}],
        "to leave out `num_classes`",
    ),
    # torch.manual_seed: "ValueError: Overflow when unpacking long long"
    ("seed", 2**64, "(a 64-bit seed)"),
    ("train", {"seed": 2**64}, "(a 64-bit seed)"),
    # numpy: "MemoryError" rendering the first image
    ("dataset_args", {"image_size": 100000}, "to hold sides <= 4096"),
]
PARAMS_BY_ID = {(p.command, p.name): p for p in cli_params()}


@pytest.mark.parametrize(
    ("command", "name", "value", "says"),
    CLI_REGRESSIONS,
    ids=[f"{c[0]}-{c[2]}" for c in CLI_REGRESSIONS],
)
def test_fixed_cli_values(
    workspace: Workspace, command: str, name: str, value: Any, says: str
) -> None:
    files = workspace.fresh()
    param = PARAMS_BY_ID[(command, name)]
    outcome = run_cli(cli_argv(param, resolve(value, files), files, context=False))
    assert_refused(outcome, [says])


@pytest.mark.parametrize(
    ("key", "value", "says"), CONFIG_REGRESSIONS, ids=[f"{c[0]}-{c[1]}" for c in CONFIG_REGRESSIONS]
)
def test_fixed_config_values(workspace: Workspace, key: str, value: Any, says: str) -> None:
    check_config_value(workspace, key, value, sure=True, says=says)
