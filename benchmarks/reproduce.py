"""Rerun a published table from its documented commands and compare it, cell by cell.

    .venv/bin/python benchmarks/reproduce.py NAME [--seeds K] [--from-seed S] [--reuse] [--dry-run]

NAME is a spec, ``benchmarks/reproduce/NAME.toml``: the ``document`` holding the table (the
one owner of the published numbers: parsed here, never copied), how to find each ``table``
and map its rows (defenses) and columns onto results cells, the documented ``commands``, the
``results`` file the last one writes (bench results.json; ``reader = "threats"``: the JSON of
benchmarks/threats.py), ``seed_override`` (appended to each command for another seed, and
where that seed's results land), the ``tolerance`` (absolute: the claimed seed spread; a
``column_tolerance`` table gives columns, by header, their own, and a ``row_tolerance``
table rows that spread more theirs, over all their cells), and the ``commit`` and
``processor`` the table was measured at. A column maps to ``clean``, ``FAMILY@COLUMN`` (an
eps) or ``certified@SIGMA@RADIUS@FIELD`` (a field of the bench's certified record, e.g.
``certified_miou``); a list of them maps a cell that shows several numbers joined by " / ".

Per cell it prints the published number, the measured one (``--seeds K``: the mean over
seeds published .. published + K - 1, each in its own out dir, and the spread min..max;
``--from-seed S`` starts at seed S instead, e.g. one seed the table did not average) and
whether it lies within the tolerance, then ``reproduce NAME: K of N cells within
tolerance`` (with several seeds, before it, the spread they measured per tolerance); exit
status 0 when all are, 1 otherwise or when a command fails, 2 for bad
input. Commands run through the shell from the repository root, this interpreter's bin
directory first on PATH. ``--dry-run`` parses and prints, running nothing; ``--reuse`` skips
a seed whose results exist (without, the bench's cache makes a rerun cheap anyway).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from robustseg._provenance import machine_line, machine_summary
from robustseg.errors import ConfigError

sys.path.insert(0, str(Path(__file__).parent))  # threats.py, beside this script

ROOT = Path(__file__).resolve().parents[1]
SPECS = Path(__file__).resolve().parent / "reproduce"
_MISSING: Any = object()
#: The keys of a spec and of each of its [[table]] entries: (type, default; _MISSING: needed).
_SPEC_KEYS: dict[str, tuple[Any, Any]] = {
    "document": (str, _MISSING), "table": (list, _MISSING), "commands": (list, _MISSING),
    "results": (str, _MISSING), "reader": (str, "bench"), "seed": (int, _MISSING),
    "seed_override": (dict, None), "tolerance": (float | int, _MISSING),
    "tolerance_note": (str, _MISSING), "commit": (str, _MISSING), "processor": (str, _MISSING),
    "row_tolerance": (dict, {}), "column_tolerance": (dict, {}),
}  # fmt: skip
_TABLE_KEYS: dict[str, tuple[Any, Any]] = {
    "header": (str, None), "heading": (str, None), "index": (int, 0), "model": (str, ""),
    "attack": (str, ""), "family": (str, "lp"), "columns": (dict, {}), "rows": (dict, {}),
}  # fmt: skip
_OVERRIDE_KEYS: dict[str, Any] = {"append": (list, _MISSING), "results": (str, _MISSING)}


@dataclass(frozen=True)
class TableSpec:
    """Where a table is (``header`` row, or ``heading`` and ``index``), how its cells map to
    results: ``model``, ``attack``, ``family`` (of eps columns), ``columns`` (header -> a key,
    or a list of keys for a cell of numbers joined by " / ", where the header is neither
    ``clean`` nor an eps), ``rows`` (shown name -> defense label)."""

    header: str | None
    heading: str | None
    index: int
    model: str
    attack: str
    family: str
    columns: dict[str, str | list[str]]
    rows: dict[str, str]


@dataclass(frozen=True)
class Spec:
    """A reproducible table: ``benchmarks/reproduce/NAME.toml`` (see the module docstring)."""

    name: str
    path: Path
    document: str
    table: tuple[TableSpec, ...]
    commands: list[str]
    results: str
    reader: str
    seed: int
    seed_override: dict[str, Any] | None  # append: one per command; results; {seed} in both
    tolerance: float
    tolerance_note: str
    commit: str
    processor: str
    row_tolerance: dict[str, float]
    column_tolerance: dict[str, float]

    def tolerance_of(self, row: str, column: str | None = None) -> float:
        """The tolerance of a cell: its row's own in ``row_tolerance``, else its column's in
        ``column_tolerance`` (``column``: the table's header), else ``tolerance``."""
        if row in self.row_tolerance:
            return float(self.row_tolerance[row])
        return float(self.column_tolerance.get(column or "", self.tolerance))


def known_names(specs: Path = SPECS) -> list[str]:
    """The names of the specs in ``specs``."""
    return sorted(p.stem for p in specs.glob("*.toml"))


def _fields(data: Any, keys: dict[str, tuple[Any, Any]], where: str) -> dict[str, Any]:
    """``data`` checked against ``keys``: no unknown key, every needed one, the right types."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where} is not a TOML table")
    if unknown := sorted(set(data) - set(keys)):
        raise ConfigError(f"{where}: unknown key(s) {unknown}", hint=f"known: {sorted(keys)}")
    fields = {}
    for key, (kind, default) in keys.items():
        value = data.get(key, default)
        if value is _MISSING:
            raise ConfigError(f"{where}: the key `{key}` is missing", hint="add it (see --help)")
        if value is not default and (not isinstance(value, kind) or isinstance(value, bool)):
            raise ConfigError(f"{where}: `{key}` = {value!r} is not of type {kind}")
        fields[key] = value
    return fields


def load_spec(name: str, specs: Path = SPECS) -> Spec:
    """Read and check ``specs/NAME.toml``.

    Raises:
        ConfigError: an unknown name (listing the known ones), a file that is not TOML, or a
            missing, unknown or mistyped key, naming the file and the key.
    """
    path = specs / f"{name}.toml"
    if not path.is_file():
        known = ", ".join(known_names(specs))
        raise ConfigError(f"unknown table {name!r}: known are {known}", hint=f"no {path}")
    try:
        fields = _fields(tomllib.loads(path.read_text(encoding="utf-8")), _SPEC_KEYS, str(path))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read {path}: {exc}") from None
    if fields["reader"] not in ("bench", "threats"):
        raise ConfigError(f"{path}: `reader` = {fields['reader']!r} is not bench or threats")
    tables = [TableSpec(**_fields(t, _TABLE_KEYS, f"{path} [[table]] {i}"))
              for i, t in enumerate(fields["table"])]  # fmt: skip
    if fields["reader"] == "threats":  # threats.py's own header -> key map, unless overridden
        import threats  # beside this script (on sys.path, see above)

        tables = [replace(t, columns={**dict(threats.UNIVERSAL_COLUMNS), **t.columns})
                  for t in tables]  # fmt: skip
    for i, table in enumerate(tables):
        if (table.header is None) == (table.heading is None):
            raise ConfigError(f"{path} [[table]] {i}: give one of `header` or `heading`")
        if fields["reader"] == "bench" and not (table.model and table.attack):
            raise ConfigError(f"{path} [[table]] {i}: a bench table needs `model` and `attack`")
    fields["table"] = tuple(tables)
    for kind in ("row_tolerance", "column_tolerance"):
        for where, value in fields[kind].items():
            if not isinstance(value, float | int) or isinstance(value, bool) or value < 0:
                raise ConfigError(f"{path} [{kind}]: {where!r} = {value!r} is not a tolerance")
    if (override := fields["seed_override"]) is not None:
        _fields(override, _OVERRIDE_KEYS, f"{path} [seed_override]")
        if len(override["append"]) != len(fields["commands"]):
            raise ConfigError(f"{path}: [seed_override] `append` needs one entry per command")
    return Spec(name=name, path=path, **{**fields, "tolerance": float(fields["tolerance"])})


def doc_line(spec: Spec) -> str:
    """The line right below the table in its document, naming the spec's facts."""
    commit = "commit unknown" if spec.commit == "unknown" else f"commit `{spec.commit}`"
    own = {**spec.column_tolerance, **spec.row_tolerance}  # columns first, then rows
    named = ", ".join(f"{name} ±{value:g}" for name, value in own.items())
    return (
        f"Reproduce: `.venv/bin/python benchmarks/reproduce.py {spec.name}` ({commit}, "
        f"processor {spec.processor}, tolerance ±{spec.tolerance:g}"
        + (f" ({named})" if named else "")
        + f" = {spec.tolerance_note})."
    )


@dataclass(frozen=True)
class Table:
    """A Markdown table: the heading above it, its header and body cells, the line after it."""

    heading: str
    header: list[str]
    rows: list[list[str]]
    end: int


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _is_rule(line: str) -> bool:
    return line.strip()[:1] == "|" and "-" in line and set(line.strip()) <= set("|:- ")


def parse_tables(text: str) -> list[Table]:
    """Every table of a Markdown text (outside code fences), with the heading above it."""
    lines, tables, heading, fenced, i = text.splitlines(), [], "", False, 0
    while i < len(lines):
        line = lines[i].strip()
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and line.startswith("#"):
            heading = line.lstrip("#").strip()
        elif not fenced and line.startswith("|") and i + 1 < len(lines) and _is_rule(lines[i + 1]):
            end = i + 2
            while end < len(lines) and lines[end].strip().startswith("|"):
                end += 1
            rows = [_cells(row) for row in lines[i + 2 : end]]
            tables.append(Table(heading, _cells(line), rows, end))
            i = end
            continue
        i += 1
    return tables


def find_table(tables: list[Table], spec: TableSpec, where: str) -> Table:
    """The one table ``spec`` locates, or a ConfigError saying how many matched."""
    if spec.header is not None:
        found, what = [t for t in tables if t.header == _cells(spec.header)], spec.header
    else:
        under = [t for t in tables if t.heading == spec.heading]
        found, what = under[spec.index : spec.index + 1], f"#{spec.index} under {spec.heading!r}"
    if len(found) != 1:
        raise ConfigError(f"{where}: {len(found)} tables match {what!r}, not one",
                          hint="give the exact header row, or `heading` and `index`")  # fmt: skip
    return found[0]


@dataclass(frozen=True)
class Cell:
    """A published number and its results cell (``key``: ``clean`` or ``FAMILY@COLUMN``)."""

    title: str
    row: str
    column: str
    published: float
    model: str
    defense: str
    attack: str
    key: str
    header: str = ""  # the table's column header (``column`` adds " #2" to a cell's 2nd number)


def column_keys(spec: TableSpec, column: str, where: str) -> list[str]:
    """The results cells of a column, one per number its cells show: ``columns`` of the
    spec, else ``clean`` or an eps."""
    if column in spec.columns:
        keys = spec.columns[column]
        keys = [keys] if isinstance(keys, str) else keys
        if not keys or not all(isinstance(k, str) for k in keys):
            raise ConfigError(f"{where}: column {column!r} maps to {keys!r}, not keys")
        for key in keys:
            if key.startswith("certified@"):
                _certified_key(key, f"{where}, column {column!r}")
        return keys
    if column == "clean":
        return [column]
    try:
        return [f"{spec.family}@{float(column):g}"]
    except ValueError:
        hint = f"map it in the table's `columns`: {column!r} = 'FAMILY@KEY'"
        raise ConfigError(f"{where}: column {column!r} maps to no cell", hint=hint) from None


def _certified_key(key: str, where: str) -> tuple[float, float, str]:
    """``(sigma, radius, field)`` of a ``certified@SIGMA@RADIUS@FIELD`` key, or a ConfigError."""
    import dataclasses

    from robustseg.rundir.records import CertifiedCell

    fields = {f.name for f in dataclasses.fields(CertifiedCell)}
    parts = key.split("@")
    try:
        if len(parts) != 4 or parts[3] not in fields:
            raise ValueError
        return float(parts[1]), float(parts[2]), parts[3]
    except ValueError:
        raise ConfigError(f"{where}: {key!r} is not certified@SIGMA@RADIUS@FIELD",
                          hint=f"FIELD: one of {sorted(fields)}") from None  # fmt: skip


def _numbers(text: str, count: int, where: str) -> list[float]:
    """The ``count`` numbers of a cell ("0.5", "**0.5**", "0.5 / 0.4"), or a ConfigError."""
    parts = [p.strip("* ") for p in text.split(" / ")]
    try:
        if len(parts) != count:
            raise ValueError
        return [float(p) for p in parts]
    except ValueError:
        what = "one number" if count == 1 else f"{count} numbers joined by ' / '"
        raise ConfigError(f"{where}: {text!r} is not {what}") from None


def published_cells(spec: Spec, root: Path = ROOT) -> list[Cell]:
    """Every cell of the spec's tables, parsed from its document."""
    try:
        tables, cells = parse_tables((root / spec.document).read_text(encoding="utf-8")), []
    except OSError as exc:
        raise ConfigError(f"{spec.path}: cannot read `document` {spec.document}: {exc}") from None
    for n, table_spec in enumerate(spec.table):
        where = f"{spec.document} (spec {spec.path.name}, table {n})"
        table = find_table(tables, table_spec, where)
        keys = [column_keys(table_spec, c, where) for c in table.header[1:]]
        title = table_spec.heading or table.header[0]
        for row in table.rows:
            label = row[0].strip("`* ")
            defense = table_spec.rows.get(label, label)
            if len(row) != len(table.header):
                raise ConfigError(f"{where}: row {label!r} has {len(row)} cells, not "
                                  f"{len(table.header)}")  # fmt: skip
            for column, parts, text in zip(table.header[1:], keys, row[1:], strict=True):
                values = _numbers(text, len(parts), f"{where}, row {label!r}, column {column!r}")
                for i, (key, value) in enumerate(zip(parts, values, strict=True)):
                    shown = column if len(parts) == 1 else f"{column} #{i + 1}"
                    cells.append(Cell(title, label, shown, value, table_spec.model, defense,
                                      table_spec.attack, key, column))  # fmt: skip
    if unknown := sorted(set(spec.column_tolerance) - {c.header for c in cells}):
        raise ConfigError(f"{spec.path} [column_tolerance]: {unknown} name no column of the "
                          f"tables in {spec.document}")  # fmt: skip
    return cells


def bench_values(path: Path, cells: list[Cell]) -> list[float | None]:
    """The measured value of each cell in a bench results.json (``None``: missing): the mIoU
    of ``clean`` and ``FAMILY@COLUMN``, the field of ``certified@SIGMA@RADIUS@FIELD``."""
    from robustseg.rundir.results import BenchResults

    results, values = BenchResults.load(path), []
    for cell in cells:
        model, defense, (family, _, column) = cell.model, cell.defense, cell.key.partition("@")
        if family == "certified":
            sigma, radius, field = _certified_key(cell.key, str(path))
            record = results.certified_cell(model, defense, sigma, radius)
            value = None if record is None else getattr(record, field)
        else:
            found = (
                results.clean_cell(model, defense)
                if cell.key == "clean"
                else results.family_cell(model, defense, cell.attack, family, float(column))
            )
            value = None if found is None else found.miou
        values.append(None if value is None else float(value))
    return values


def measured_on(path: Path) -> str:
    """Where a results file (bench or threats.py JSON) was measured: processor, torch
    threads, commit; for a bench, of the machines that computed its trainings and cells
    (``computed_on``, with their counts when there are several), not the one that merged."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        machines = data.get("computed_on") or [{"machine": data.get("machine")}]
    except (OSError, ValueError, AttributeError):
        return "not recorded"
    parts = []
    for entry in machines:
        machine = entry.get("machine") if isinstance(entry, dict) else None
        part = machine_line(machine if isinstance(machine, dict) else None)
        if len(machines) > 1:
            part += f" ({entry.get('trainings', 0)} trainings, {entry.get('cells', 0)} cells)"
        parts.append(part)
    return "; ".join(parts)


def machine_parts(machine: dict[str, Any]) -> tuple[str, str | None]:
    """``("PROCESSOR (GENERATION, ISA), N cores, T torch threads", commit or None)`` of a
    results file's ``machine`` record (``machine_info()``; see ``machine_summary``)."""
    return machine_summary(machine), machine.get("commit") or None


def seed_spread(runs: list[list[float | None]]) -> float | None:
    """The largest distance of one seed's value from the seeds' mean over all cells
    (``None`` with one seed or a missing value)."""
    if len(runs) < 2:
        return None
    largest = 0.0
    for values in zip(*runs, strict=True):
        if any(v is None or math.isnan(v) for v in values):
            return None
        mean = statistics.fmean(v for v in values if v is not None)
        largest = max(largest, *(abs(v - mean) for v in values if v is not None))
    return largest


def threat_values(path: Path, cells: list[Cell]) -> list[float | None]:
    """The measured mIoU of each cell in benchmarks/threats.py's JSON (``None``: missing)."""
    import threats  # beside this script (on sys.path, see above)

    try:
        models = json.loads(path.read_text(encoding="utf-8"))["models"]
    except (OSError, ValueError, KeyError) as exc:
        raise ConfigError(f"cannot read the threat results {path}: {exc!r}") from None
    values: list[float | None] = []
    for cell in cells:
        try:
            values.append(float(threats.column_value(models[cell.defense], cell.key)))
        except (KeyError, TypeError, ValueError, statistics.StatisticsError):
            values.append(None)
    return values


def seed_plan(spec: Spec, seeds: int, first: int | None = None) -> list[tuple[int, list[str], str]]:
    """``(seed, commands, results)`` for the ``seeds`` seeds from ``first`` (default: the
    published one): the published seed as documented, others overridden."""
    if seeds < 1:
        raise ConfigError(f"--seeds {seeds}: give at least 1")
    first = spec.seed if first is None else first
    if first < 0:
        raise ConfigError(f"--from-seed {first}: give a seed >= 0")
    plan, override = [], spec.seed_override
    for seed in range(first, first + seeds):
        if seed == spec.seed:
            plan.append((seed, list(spec.commands), spec.results))
            continue
        if override is None:
            raise ConfigError(f"seed {seed}: {spec.path} has no [seed_override], so its "
                              "commands measure the published seed only",
                              hint="drop --seeds and --from-seed")  # fmt: skip
        added = [str(a).format(seed=seed) for a in override["append"]]
        commands = [f"{c} {a}".rstrip() for c, a in zip(spec.commands, added, strict=True)]
        plan.append((seed, commands, override["results"].format(seed=seed)))
    return plan


def run_seed(commands: list[str], results: Path, root: Path, reuse: bool) -> None:
    """Run one seed's commands from ``root`` (none under ``reuse`` when ``results`` exists)."""
    if reuse and results.exists():
        print(f"  --reuse: {results} exists, its commands are not rerun", flush=True)
        return
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    for command in commands:
        print(f"  $ {command}", flush=True)
        subprocess.run(command, shell=True, cwd=root, env={**os.environ, "PATH": path}, check=True)


def _row(*cells: str) -> str:
    return "  ".join(c.ljust(w) for c, w in zip(cells, (12, 16, 10, 24, 3), strict=False)).rstrip()


def _titled(spec: Spec, cells: list[Cell], *columns: str) -> Any:
    """``(index, cell)`` of each cell, printing a title and ``columns`` before each table."""
    for i, cell in enumerate(cells):
        if i == 0 or cell.title != cells[i - 1].title:
            print(f"\n[{spec.document}: {cell.title}]\n" + _row(*columns))
        yield i, cell


def print_dry_run(spec: Spec, cells: list[Cell], plan: list[tuple[int, list[str], str]]) -> None:
    """The commands of each seed, then the published cells with their results cells."""
    print(doc_line(spec))
    for seed, commands, results in plan:
        print(f"seed {seed}: writes {results}\n" + "\n".join(f"  $ {c}" for c in commands))
    for _, cell in _titled(spec, cells, "row", "column", "published", "cell"):
        where = " / ".join(filter(None, (cell.model, cell.defense, cell.attack, cell.key)))
        print(_row(cell.row, cell.column, f"{cell.published:.3f}", where))
    print(f"\ndry run: {len(cells)} published cells, nothing run")


def print_comparison(spec: Spec, cells: list[Cell], runs: list[list[float | None]]) -> int:
    """One line per cell (published, measured, within); returns how many are within."""
    within = 0
    for i, cell in _titled(spec, cells, "row", "column", "published", "measured", "within"):
        values = [run[i] for run in runs]
        found = [v for v in values if v is not None and not math.isnan(v)]
        mean = statistics.fmean(found) if found and len(found) == len(values) else None
        shown = "-" if mean is None else f"{mean:.3f}"
        if mean is not None and len(values) > 1:
            shown += f" ({min(found):.3f}..{max(found):.3f})"
        tolerance = spec.tolerance_of(cell.row, cell.header)
        ok = mean is not None and abs(mean - cell.published) <= tolerance + 1e-9
        within += ok
        print(_row(cell.row, cell.column, f"{cell.published:.3f}", shown, "yes" if ok else "no"))
    return within


def tolerance_groups(spec: Spec, cells: list[Cell]) -> dict[str | None, tuple[float, list[int]]]:
    """The cells (indices) of each tolerance the table claims: ``None`` for those with the
    table's own, a row's name for a row with its own, ``column 'HEADER'`` for a column's."""
    groups: dict[str | None, tuple[float, list[int]]] = {}
    for i, cell in enumerate(cells):
        name = None
        if cell.row in spec.row_tolerance:
            name = cell.row
        elif cell.header in spec.column_tolerance:
            name = f"column {cell.header!r}"
        groups.setdefault(name, (spec.tolerance_of(cell.row, cell.header), []))[1].append(i)
    return groups


def print_spreads(spec: Spec, cells: list[Cell], runs: list[list[float | None]]) -> None:
    """The seeds' spread against the tolerance the table claims, one line per tolerance
    (nothing with one seed)."""
    groups = tolerance_groups(spec, cells)
    for name, (tolerance, indices) in sorted(groups.items(), key=lambda g: g[0] is not None):
        spread = seed_spread([[run[i] for i in indices] for run in runs])
        if spread is None:
            continue
        if name is None:
            where = "the cells without their own" if len(groups) > 1 else "all cells"
            print(f"measured seed spread: {spread:.3f} (the largest distance of one seed from "
                  f"the {len(runs)}-seed mean over {where}); the table claims "
                  f"{tolerance:g}")  # fmt: skip
        else:
            print(f"measured seed spread of {name}: {spread:.3f}; the table claims "
                  f"{tolerance:g}")  # fmt: skip


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name", help=f"the table: one of {', '.join(known_names())}")
    parser.add_argument("--seeds", type=int, default=1, help="rerun with K seeds (default 1)")
    parser.add_argument("--from-seed", type=int, default=None, help="the first seed (default: "
                        "the published one; another checks the table out of sample)")  # fmt: skip
    parser.add_argument("--reuse", action="store_true", help="skip the commands of a seed whose "
                        "results exist (the bench's cache makes a rerun cheap anyway)")  # fmt: skip
    parser.add_argument("--dry-run", action="store_true", help="parse and print, run nothing")
    parser.add_argument("--specs", type=Path, default=SPECS, help="folder of the NAME.toml specs")
    parser.add_argument("--root", type=Path, default=ROOT, help="where documents and commands are")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    args = parse_args(argv)
    try:
        spec = load_spec(args.name, args.specs)
        cells, plan = published_cells(spec, args.root), seed_plan(spec, args.seeds, args.from_seed)
        if args.dry_run:
            print_dry_run(spec, cells, plan)
            return 0
        read = threat_values if spec.reader == "threats" else bench_values
        runs = []
        for seed, commands, results in plan:
            print(f"seed {seed}:", flush=True)
            run_seed(commands, args.root / results, args.root, args.reuse)
            runs.append(read(args.root / results, cells))
            print(f"  measured on: {measured_on(args.root / results)}", flush=True)
    except ConfigError as exc:
        print(f"Error: {exc.message}" + (f"\n  {exc.hint}" if exc.hint else ""), file=sys.stderr)
        return 2
    except subprocess.CalledProcessError as exc:
        print(f"Error: `{exc.cmd}` exited with status {exc.returncode}", file=sys.stderr)
        return 1
    within = print_comparison(spec, cells, runs)
    print_spreads(spec, cells, runs)
    print(f"reproduce {spec.name}: {within} of {len(cells)} cells within tolerance")
    return 0 if within == len(cells) else 1


if __name__ == "__main__":
    sys.exit(main())
