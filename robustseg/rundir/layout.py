"""Where every file of a bench output directory lives: the one owner of its layout.

::

    OUT/
      bench.json                  the config the reports in OUT belong to
      results.json                the results (written by the bench)
      report.html matrix.csv matrix.md heatmap.png curves.png   the reports
      .reports.json               the key of the results and report code they were drawn from
      cache/train/<train-hash>/   engine checkpoints and logs (metrics.jsonl); done.json once
                                  finished
      cache/cells/<cell-hash>.json  scores of one (trained model, attack, eps)
      cache/cells/<cell-hash>.npy   its per-image confusion matrices [N, C, C]
      cache/cells/<cell-hash>.gallery.npz  the report's gallery (one cell per training)
      cache/cells/<cell-hash>.fitted.safetensors (+ .fitted.json)  a fitted cell's state
      cache/cells/<cell-hash>.patch.png, .scenes.png  a patch cell's patch and scenes
      cache/cells/<cell-hash>.universal.png  a universal cell's perturbation, amplified
      cache/claims/               the claims of workers sharing OUT
      cache/workers/<worker>.jsonl  what each worker computed
      exports/<model>__<defense>.onnx (+ .int8.onnx)  with the bench's `export` key: each
                                  training's best checkpoint as ONNX (and INT8)

No record holds the output path: a results directory can be copied or moved. Every cached
file records a digest, checked where it is read (:mod:`robustseg.rundir.store`,
:mod:`robustseg._digest`).
"""

from __future__ import annotations

import re
from pathlib import Path

from robustseg.errors import ConfigError

__all__ = ["METRICS_LOG", "RESULTS_FILE", "RunDir"]

#: The results file of a bench directory.
RESULTS_FILE = "results.json"
#: The engine's per-epoch log in a training's folder.
METRICS_LOG = "metrics.jsonl"
_SAFE = re.compile(r"[^A-Za-z0-9._=-]+")


class RunDir:
    """The paths of one bench output directory (nothing is read or written here).

    Args:
        root: the ``--out`` directory.

    Example:
        >>> RunDir(Path("runs/x")).cell_npy("ab12").as_posix()
        'runs/x/cache/cells/ab12.npy'
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.cells = self.root / "cache" / "cells"
        self.train = self.root / "cache" / "train"
        self.claims = self.root / "cache" / "claims"

    @classmethod
    def of(cls, path: str | Path) -> RunDir:
        """The bench directory named by ``path``: the directory itself or its results.json.

        Raises:
            ConfigError: ``path`` does not exist or is another file.
        """
        path = Path(path)
        if path.is_dir():
            return cls(path)
        if path.is_file() and path.name == RESULTS_FILE:
            return cls(path.parent)
        if path.exists():
            raise ConfigError(
                "Expected argument `directory` to be a bench --out directory or its "
                f"{RESULTS_FILE}, but got the file {path}"
            )
        raise ConfigError(
            f"No bench results at {path}", hint="run `robustseg bench --out DIR` first"
        )

    @property
    def bench_json(self) -> Path:
        """The config the reports belong to."""
        return self.root / "bench.json"

    @property
    def results_json(self) -> Path:
        """The results of the run."""
        return self.root / RESULTS_FILE

    @property
    def reports_stamp(self) -> Path:
        """The key of the results and report code the reports were drawn from."""
        return self.root / ".reports.json"

    def report_file(self, name: str) -> Path:
        """A report file (``report.html``, ``matrix.md`` ...) of the directory."""
        return self.root / name

    def train_dir(self, train_hash: str) -> Path:
        """The engine's output directory of one training."""
        return self.train / train_hash

    def training_done(self, train_hash: str) -> Path:
        """The record that marks a training finished."""
        return self.train_dir(train_hash) / "done.json"

    def metrics_log(self, train_hash: str) -> Path:
        """The engine's per-epoch log of one training."""
        return self.train_dir(train_hash) / METRICS_LOG

    def cell_json(self, cell_hash: str) -> Path:
        """The record (scores) of a cell; written last, so it marks the cell complete."""
        return self.cells / f"{cell_hash}.json"

    def cell_npy(self, cell_hash: str) -> Path:
        """The per-image confusion matrices ``[N, C, C]`` of a cell."""
        return self.cells / f"{cell_hash}.npy"

    def gallery(self, cell_hash: str) -> Path:
        """The report's gallery captured with a cell."""
        return self.cells / f"{cell_hash}.gallery.npz"

    def fitted_path(self, cell_hash: str) -> Path:
        """Where the fitted state of a universal or patch cell is saved (its sidecar beside
        it, ``.fitted.json``)."""
        return self.cells / f"{cell_hash}.fitted.safetensors"

    def patch_png(self, cell_hash: str) -> Path:
        """Where the patch of a patch cell is saved, as printed."""
        return self.cells / f"{cell_hash}.patch.png"

    def scenes_png(self, cell_hash: str) -> Path:
        """Where the first test scenes with a patch cell's patch placed are saved."""
        return self.cells / f"{cell_hash}.scenes.png"

    def universal_png(self, cell_hash: str) -> Path:
        """Where the perturbation of a universal cell is saved, amplified to be visible."""
        return self.cells / f"{cell_hash}.universal.png"

    def export_file(self, model: str, defense: str, *, int8: bool = False) -> Path:
        """Where a training's ONNX export goes (its INT8 copy with ``int8``); characters
        other than letters, digits and ``._=-`` in the labels become ``_``.

        Example:
            >>> RunDir(Path("r")).export_file("segformer", "hidden-at", int8=True).as_posix()
            'r/exports/segformer__hidden-at.int8.onnx'
        """
        stem = _SAFE.sub("_", f"{model}__{defense}")
        return self.root / "exports" / (stem + (".int8.onnx" if int8 else ".onnx"))

    def worker_log(self, worker: str) -> Path:
        """The log of what one worker computed (``/`` in its name becomes ``_``)."""
        return self.root / "cache" / "workers" / f"{worker.replace('/', '_')}.jsonl"
