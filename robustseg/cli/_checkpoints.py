"""The checkpoint file ``--checkpoint`` names: a file, a run folder, or a bench's training.

A bench output folder holds one checkpoint per (model, defense); ``--training
MODEL/DEFENSE`` picks one by the labels ``robustseg show`` prints.
"""

from __future__ import annotations

from pathlib import Path

from robustseg.errors import CheckpointError, ConfigError

__all__ = ["bench_trainings", "resolve_checkpoint"]


def bench_trainings(root: Path) -> dict[str, Path]:
    """``{"MODEL/DEFENSE": checkpoint}`` of the finished, intact trainings of a bench folder."""
    from robustseg.rundir.store import BenchStore

    store = BenchStore(root)
    found: dict[str, Path] = {}
    folders = sorted(p for p in store.train.iterdir() if p.is_dir()) if store.train.is_dir() else []
    for folder in folders:
        record = store.training_record(folder.name)
        if record is not None and isinstance(record.get("checkpoint"), str):
            found[f"{record['model']}/{record['defense']}"] = root / record["checkpoint"]
    return found


def _is_bench(path: Path) -> bool:
    from robustseg.rundir.layout import RunDir

    layout = RunDir(path)
    return path.is_dir() and (layout.bench_json.is_file() or layout.train.is_dir())


def resolve_checkpoint(path: Path, training: str | None) -> Path:
    """The checkpoint file of ``--checkpoint`` (and ``--training`` for a bench folder).

    Raises:
        CheckpointError: nothing there, a folder without a checkpoint, or a bench folder
            without the named training (the available ones listed).
        ConfigError: ``--training`` with a path that is not a bench folder.
    """
    from robustseg.models.checkpoint_entry import checkpoint_file

    if not _is_bench(path):
        if training is not None:
            raise ConfigError(
                f"Expected `--checkpoint`='{path}' to be a bench output folder with "
                f"`--training`, but it is not one",
                hint="leave out --training for a checkpoint file or a training run folder",
            )
        return checkpoint_file(path)
    trainings = bench_trainings(path)
    listed = ", ".join(trainings) or "none finished yet"
    if training is None or training not in trainings:
        given = "no `--training`" if training is None else f"`--training`='{training}'"
        raise CheckpointError(
            f"Expected `--training` MODEL/DEFENSE for the bench folder '{path}', but got "
            f"{given}; its trainings: {listed}",
            hint="e.g. --training " + (next(iter(trainings)) if trainings else "segformer/none"),
        )
    return checkpoint_file(trainings[training])
