"""The bench output directory, below both the bench (which writes it) and the report (which
reads it): its layout, its results and the cached files the report draws.

- :mod:`robustseg.rundir.layout`: :class:`RunDir`, every path of the directory;
- :mod:`robustseg.rundir.store`: :class:`BenchStore`, atomic reads and writes of it;
- :mod:`robustseg.rundir.results`: :class:`BenchResults`, results.json and its schema;
- :mod:`robustseg.rundir.records`: the cell, training and sanity records of the results;
- :mod:`robustseg.rundir.labels`: how eps, scores and components are labelled in tables;
- :mod:`robustseg.rundir.gallery`: the gallery images captured with a cell.

Example:
    >>> from robustseg.rundir import BenchResults, RunDir
    >>> RunDir("runs/x").results_json.name
    'results.json'
"""

from robustseg.rundir.layout import RunDir
from robustseg.rundir.results import SCHEMA, BenchResults

__all__ = ["SCHEMA", "BenchResults", "RunDir"]
