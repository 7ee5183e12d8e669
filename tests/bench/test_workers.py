"""Bench workers on one output directory: each unit computed once, kill -9 taken over, shards.

Every test compares with a single-process ``run_bench`` of the same grid: the per-image
confusion matrices of every cell must be identical.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from robustseg._provenance import machine_info
from robustseg.bench import BenchConfig, ComponentSpec, run_bench
from robustseg.bench.cache_format import open_cache
from robustseg.bench.claims import ClaimBoard, process_alive
from robustseg.bench.grid import prepare
from robustseg.bench.scheduler import Scheduler
from robustseg.bench.workers import parse_shard, run_worker, run_workers
from robustseg.cli.app import app
from robustseg.errors import ConfigError
from robustseg.rundir.results import BenchResults
from robustseg.rundir.store import BenchStore


def grid(out: Path) -> BenchConfig:
    """2 trainings x 3 cells (clean, pgd and fgsm at one eps)."""
    return BenchConfig(
        out=out,
        image_size=32,
        max_train_items=8,
        max_test_items=5,
        epochs=1,
        models=(ComponentSpec("segformer", {"variant": "tiny"}),),
        defenses=(
            ComponentSpec("none"),
            ComponentSpec("at", {"attack": {"name": "fgsm", "eps": 0.01}}),
        ),
        attacks=(ComponentSpec("pgd", {"steps": 1}), ComponentSpec("fgsm")),
        eps=(0.0, 0.02),
        dataset_args={"num_items": 8},
        train={"batch_size": 4, "lr": 0.05},
        eval_batch_size=5,
    )


N_TRAININGS, N_CELLS = 2, 6


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> BenchResults:
    return run_bench(grid(tmp_path_factory.mktemp("single") / "out"), progress=False)


def cell_matrices(out: Path) -> dict[str, np.ndarray]:
    return {p.stem: np.load(p) for p in (out / "cache" / "cells").glob("*.npy")}


def unit_log(out: Path) -> list[dict[str, str]]:
    lines = []
    for path in sorted((out / "cache" / "workers").glob("*.jsonl")):
        lines += [json.loads(line) for line in path.read_text().splitlines()]
    return lines


def assert_same_as_reference(out: Path, reference: BenchResults) -> None:
    ref_out = Path(reference.config["out"])
    assert cell_matrices(out).keys() == cell_matrices(ref_out).keys()
    for key, matrix in cell_matrices(ref_out).items():
        np.testing.assert_array_equal(cell_matrices(out)[key], matrix, err_msg=key)
    results = run_bench(grid(out), progress=False, merge=True)
    assert results.complete and not results.missing
    got = {c.key: c.miou for c in results.cells}
    assert got == {c.key: c.miou for c in reference.cells}


def assert_each_unit_once(out: Path, workers: set[str]) -> None:
    log = unit_log(out)
    counts = Counter((e["unit"], e["hash"]) for e in log)
    assert max(counts.values()) == 1, counts  # nothing computed twice
    records = {p.stem: json.loads(p.read_text()) for p in (out / "cache" / "cells").glob("*.json")}
    assert len(records) == N_CELLS
    for entry in log:
        if entry["unit"] == "cell":  # the logged worker is the one whose result was kept
            assert records[entry["hash"]]["worker"] == entry["worker"]
    assert {r["worker"] for r in records.values()} <= workers


@pytest.mark.slow
def test_two_worker_processes_compute_each_unit_once(
    tmp_path: Path, reference: BenchResults
) -> None:
    out = tmp_path / "out"
    run_workers(grid(out), 2, names=["wa", "wb"])
    log = unit_log(out)
    assert Counter(e["unit"] for e in log) == {"train": N_TRAININGS, "cell": N_CELLS}
    assert_each_unit_once(out, {"wa", "wb"})
    assert list((out / "cache" / "claims").glob("*.claim")) == []  # all released
    assert_same_as_reference(out, reference)
    # the workers' records name their own thread count, not the merging process's
    threads = int(os.environ.get("OMP_NUM_THREADS") or max(1, torch.get_num_threads() // 2))
    computed = BenchResults.load(out).computed_on
    assert [e["machine"]["torch_threads"] for e in computed] == [threads]
    assert (computed[0]["trainings"], computed[0]["cells"]) == (N_TRAININGS, N_CELLS)


def test_the_gallery_cell_waits_for_a_clean_cell_another_worker_computes(tmp_path: Path) -> None:
    """Computed before its clean cell, the gallery cell would be cached without its gallery
    and the gallery captured again later: it waits for the clean cell instead."""
    config = grid(tmp_path / "out")
    prep = prepare(config)
    store = BenchStore(config.out)
    open_cache(store.root)
    store.claim(config.to_dict(), prep.config_hash, overwrite=False)
    training = prep.trainings()[:1]
    plan = prep.cell_plan()
    gallery_cell = next(c for c in plan if prep.is_gallery_cell(c))
    other = ClaimBoard(store.claims, worker="other")
    mine = ClaimBoard(store.claims, worker="mine")
    scheduler = Scheduler(prep, store, mine, worker="mine", trainings=training, progress=False)
    train_hash = prep.keys.train_hash(*training[0])
    clean_hash = prep.keys.cell_hash(train_hash, None, 0.0)
    assert other.try_claim(f"cell-{clean_hash}")  # the clean cell is another's
    waiting, worked = scheduler.walk()  # trains, then evaluates what it may
    assert waiting and worked
    gallery_hash = prep.cell_hash(train_hash, gallery_cell)
    assert not store.has_cell(gallery_hash) and not store.has_cell(clean_hash)
    assert len(scheduler.summary.cells) == len(plan) - 2  # everything but clean and gallery
    other.close()  # the other worker gave up: this one computes the rest
    summary = scheduler.run(poll_s=0.01)
    assert store.has_cell(gallery_hash) and store.gallery(gallery_hash).is_file()
    assert summary.galleries == []  # the gallery came with its cell, not as a unit of its own
    assert Counter(e["unit"] for e in unit_log(config.out)) == {"train": 1, "cell": len(plan)}


VICTIM = """
import json, sys
from robustseg.bench.config import from_mapping
from robustseg.bench.workers import run_worker
run_worker(from_mapping(json.loads(sys.argv[1])), worker="victim")
"""


def _stop(pid: int) -> None:
    """SIGSTOP ``pid`` and wait until the kernel reports it stopped (``T`` in /proc)."""
    os.kill(pid, signal.SIGSTOP)
    stat = Path(f"/proc/{pid}/stat")
    for _ in range(500):
        try:
            if stat.read_text().rsplit(")", 1)[1].split()[0] in "Tt":
                return
        except OSError:  # it exited: the caller's poll() says so
            return
        time.sleep(0.002)


@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_killed_worker_is_taken_over_and_nothing_is_lost(
    tmp_path: Path, reference: BenchResults
) -> None:
    out = tmp_path / "out"
    config = grid(out)
    victim = subprocess.Popen(
        [sys.executable, "-c", VICTIM, json.dumps(config.to_dict())],
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    claims = out / "cache" / "claims"
    deadline = time.monotonic() + 120
    try:
        # Kill it mid-run: some work done, and a claim held. The victim is stopped before the
        # claim is looked at, so it cannot release the claim between the look and the kill.
        while time.monotonic() < deadline and victim.poll() is None:
            if unit_log(out) and list(claims.glob("*.claim")):
                _stop(victim.pid)
                if list(claims.glob("*.claim")):
                    break
                os.kill(victim.pid, signal.SIGCONT)
            time.sleep(0.02)
        assert victim.poll() is None, "the victim finished before it could be killed"
        os.kill(victim.pid, signal.SIGKILL)
        time.sleep(0.2)
        stale = list(claims.glob("*.claim"))
        assert stale, "the killed worker left no claim"
        # Not reaped yet: a zombie, which must count as dead.
        assert not process_alive(victim.pid)
        done_before = len(unit_log(out))
        summary = run_worker(config, worker="restarted")
    finally:
        if victim.poll() is None:
            victim.kill()
        victim.wait()
    assert summary.trained or summary.cells
    assert done_before + len(summary.trained) + len(summary.cells) <= N_TRAININGS + N_CELLS
    assert_each_unit_once(out, {"victim", "restarted"})
    assert list(claims.glob("*.claim")) == []
    assert_same_as_reference(out, reference)


def test_shards_split_the_trainings_and_merge_assembles(
    tmp_path: Path, reference: BenchResults, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    first = run_worker(grid(out), shard=(0, 2), worker="s0")
    assert len(first.trained) == 1 and len(first.cells) == N_CELLS // 2
    partial = run_bench(grid(out), progress=False, merge=True)
    assert partial.missing and not partial.complete  # merge computes nothing
    assert len(unit_log(out)) == 1 + N_CELLS // 2
    # the second shard on another host: its records name that host, not the merging one
    other_host = {**machine_info(), "cpu_model": "another processor", "torch_threads": 7}
    with monkeypatch.context() as patch:
        patch.setattr("robustseg.rundir.store.machine_info", lambda: other_host)
        second = run_worker(grid(out), shard=(1, 2), worker="s1")
    assert second.trained != first.trained and len(second.cells) == N_CELLS // 2
    assert_each_unit_once(out, {"s0", "s1"})
    assert_same_as_reference(out, reference)
    merged = BenchResults.load(out)
    assert merged.machine == machine_info()
    assert merged.computed_on == [
        {"machine": machine_info(), "trainings": 1, "cells": N_CELLS // 2},
        {"machine": other_host, "trainings": 1, "cells": N_CELLS // 2},
    ]


@pytest.mark.parametrize("value", ["2/2", "-1/2", "a/b", "1", "1/0", "", "0/2/3"])
def test_bad_shard_values_name_the_value(value: str) -> None:
    with pytest.raises(ConfigError, match=repr(value).replace("/", ".")):
        parse_shard(value)


def test_cli_rejects_a_bad_shard(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["bench", "--out", str(tmp_path), "--shard", "3/2"])
    assert isinstance(result.exception, ConfigError)
    assert "'3/2'" in result.exception.message
    assert parse_shard("1/4") == (1, 4)


def test_claims_are_exclusive_and_stale_ones_are_taken_over(tmp_path: Path) -> None:
    one = ClaimBoard(tmp_path, worker="one")
    two = ClaimBoard(tmp_path, worker="two", lease_s=0.5, heartbeat_s=0.1)
    assert one.try_claim("k") and not two.try_claim("k")
    # A dead owner on this host: its pid no longer runs.
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    record = json.loads(one.path("k").read_text())
    one.path("k").write_text(json.dumps({**record, "pid": dead.pid, "start": None}))
    assert two.try_claim("k") and two.owner("k")["worker"] == "two"
    # Another host: stale only once its heartbeat is older than the lease.
    record = json.loads(two.path("j").read_text()) if two.path("j").exists() else None
    assert record is None
    two.path("j").write_text(json.dumps({"worker": "far", "host": "elsewhere", "token": "t"}))
    assert not two.try_claim("j")
    old = time.time() - 5
    os.utime(two.path("j"), (old, old))
    assert two.try_claim("j")
    one.close()
    two.close()
    assert not list(tmp_path.glob("*.claim"))
    with pytest.raises(ConfigError, match="lease_s"):
        ClaimBoard(tmp_path, worker="x", lease_s=1, heartbeat_s=2)


def test_workers_and_torchrun_do_not_mix(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ConfigError, match="WORLD_SIZE=2"):
        run_workers(replace(grid(tmp_path)), 2)
    with pytest.raises(ConfigError, match="but got 0"):
        run_workers(grid(tmp_path), 0)
