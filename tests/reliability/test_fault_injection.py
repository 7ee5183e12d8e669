"""Faults: kill -9 of ``robustseg bench`` / ``robustseg train`` at several points, full and
read-only output directories.

The CLI runs in a subprocess through a small shim that counts the atomic renames robustseg
makes (``os.replace`` of each visible file) and, on request, SIGKILLs the process right
before or right after the N-th one, or fails the N-th temporary-file write with ENOSPC.
Other kills come at random delays or the moment a file appears. The random points are
drawn from a seeded RNG; the seed is printed (``-s`` or a failure shows it) and can be set
with ``ROBUSTSEG_FAULT_SEED`` to replay a run.

After every kill, every visible ``.json`` / ``.jsonl`` / ``.safetensors`` / ``.npy`` file
must parse completely. The final resumed run must equal an uninterrupted run with the
same seed: the bench's results matrices exactly; training's final parameters to 1e-6 and
its metrics history exactly.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import load as safetensors_load

from robustseg.models.checkpoint import read_metadata
from robustseg.models.safetensors_file import read_safetensors

SEED = int(os.environ.get("ROBUSTSEG_FAULT_SEED", "20240807"))

SHIM = r"""
import errno, os, pathlib, signal, sys
plan = os.environ.get("FAULT_PLAN", "")
log = os.environ.get("FAULT_LOG")
n, phase = (int(plan.split(":")[0]), plan.split(":")[1]) if plan else (0, "")
real_replace, real_write_bytes = os.replace, pathlib.Path.write_bytes
count = {"replace": 0, "write": 0}

def replace(src, dst, *args, **kwargs):
    name = os.path.basename(os.fspath(dst))
    if name.startswith("."):
        return real_replace(src, dst, *args, **kwargs)
    count["replace"] += 1
    if log:
        with open(log, "a") as handle:
            handle.write(f"{count['replace']} {os.fspath(dst)}\n")
    hit = count["replace"] == n
    if hit and phase == "before":
        os.kill(os.getpid(), signal.SIGKILL)
    out = real_replace(src, dst, *args, **kwargs)
    if hit and phase == "after":
        os.kill(os.getpid(), signal.SIGKILL)
    return out

def write_bytes(self, data):
    if self.name.startswith(".") and phase == "enospc":
        count["write"] += 1
        if count["write"] == n:
            real_write_bytes(self, data[: len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    return real_write_bytes(self, data)

os.replace = replace
pathlib.Path.write_bytes = write_bytes
from robustseg.cli import main
main(sys.argv[1:])
"""

BENCH_TOML = """
dataset = "synthetic-indoor"
image_size = 32
max_train_items = 8
max_test_items = 4
epochs = 2
models = [{ name = "segformer", args = { variant = "tiny" } }]
defenses = ["none", { name = "at", args = { attack = { name = "fgsm", eps = 0.01 } } }]
attacks = [{ name = "pgd", args = { steps = 2 } }, "fgsm"]
eps = [0, 0.02, 0.1]
dataset_args = { num_items = 8 }
train = { batch_size = 4, lr = 0.05 }
eval_batch_size = 4
"""

TRAIN_ARGS = [
    "train", "--model-arg", "variant=tiny", "--dataset-arg", "num_items=8",
    "--image-size", "32", "--epochs", "4", "--batch-size", "4", "--lr", "0.05",
    "--no-progress",
]  # fmt: skip


def _env(**extra: str) -> dict[str, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env.update({"HF_HUB_OFFLINE": "1", "ROBUSTSEG_NO_PLUGINS": "1", **extra})
    return env


def _start(args: list[str], **extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", SHIM, *args],
        env=_env(**extra),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _finish(proc: subprocess.Popen[str], timeout: float = 300) -> tuple[int, str]:
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def _run(args: list[str], **extra: str) -> tuple[int, str]:
    return _finish(_start(args, **extra))


def check_visible_files(root: Path) -> int:
    """Every visible result file under ``root`` parses completely; returns how many."""
    checked = 0
    for path in sorted(root.rglob("*")):
        if path.name.startswith(".") or not path.is_file():
            continue
        try:
            if path.suffix == ".json":
                json.loads(path.read_text())
            elif path.suffix == ".jsonl":
                for line in path.read_text().splitlines():
                    json.loads(line)
            elif path.suffix == ".safetensors":
                # One read (one inode): opening by path twice could mix two versions.
                safetensors_load(path.read_bytes())
            elif path.suffix == ".npy":
                np.load(path, allow_pickle=False)
            else:
                continue
        except FileNotFoundError:
            continue  # renamed away between listing and reading: not a torn file
        checked += 1
    return checked


def _kill_when(
    proc: subprocess.Popen[str], root: Path, ready: Callable[[], bool], limit: float = 240
) -> bool:
    """SIGKILL ``proc`` as soon as ``ready()``; scan visible files while waiting."""
    deadline = time.monotonic() + limit
    while proc.poll() is None and time.monotonic() < deadline:
        if ready():
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return True
        if root.exists():
            check_visible_files(root)
        time.sleep(0.01)
    return False


def _kill_at_random_time(args: list[str], out: Path, rng: random.Random) -> None:
    """Start the CLI, SIGKILL it after a random 0.5-4 s, check every visible file."""
    delay = rng.uniform(0.5, 4.0)
    print(f"kill after {delay:.2f} s")
    proc = _start(args)
    started = time.monotonic()
    _kill_when(proc, out, lambda: time.monotonic() - started > delay)
    check_visible_files(out)


def _killed(code: int) -> bool:
    return code == -signal.SIGKILL


def _cells(out: Path) -> list[tuple[Any, ...]]:
    results = json.loads((out / "results.json").read_text())
    assert results["complete"], results["missing"]
    keys = ("model", "defense", "attack", "eps", "miou", "pixel_accuracy", "per_class_iou")
    return sorted(tuple(json.dumps(c[k], sort_keys=True) for k in keys) for c in results["cells"])


@pytest.mark.slow
def test_bench_killed_at_several_points_resumes_to_the_same_results(tmp_path: Path) -> None:
    rng = random.Random(SEED)
    print(f"fault seed {SEED} (set ROBUSTSEG_FAULT_SEED to replay)")
    config = tmp_path / "tiny.toml"
    config.write_text(BENCH_TOML)
    reference, out = tmp_path / "reference", tmp_path / "killed"
    log = tmp_path / "writes.log"
    code, err = _run(["bench", str(config), "--out", str(reference), "--no-progress"],
                     FAULT_LOG=str(log))  # fmt: skip
    assert code == 0, err
    writes = len(log.read_text().splitlines())
    assert writes > 30  # trainings, cells and reports all go through atomic renames
    args = ["bench", str(config), "--out", str(out), "--no-progress"]

    # 1-2: right after / right before the N-th rename (N drawn from the first half).
    for phase in ("after", "before"):
        n = rng.randint(1, writes // 2)
        print(f"kill {phase} rename {n}")
        code, err = _run(args, FAULT_PLAN=f"{n}:{phase}")
        assert _killed(code), f"run did not die at rename {n} ({phase}): {code} {err}"
        assert check_visible_files(out) >= 1
    # 3: while a cell is half stored (its .npy is there, its .json is not yet).
    proc = _start(args)

    def cell_half_written() -> bool:
        return any(not p.with_suffix(".json").exists() for p in out.glob("cache/cells/*.npy"))

    hit = _kill_when(proc, out, cell_half_written)
    print(f"kill between a cell's .npy and .json: {hit}")
    if not hit:
        _finish(proc)
    check_visible_files(out)
    # 4: at a random moment.
    _kill_at_random_time(args, out, rng)

    finished = {
        p: p.stat().st_mtime_ns
        for pattern in ("cache/train/*/done.json", "cache/cells/*.json")
        for p in out.glob(pattern)
    }
    assert finished, "some work should have finished before the last kill"
    code, err = _run(args)
    assert code == 0, err
    assert all(p.stat().st_mtime_ns == mtime for p, mtime in finished.items()), "work redone"
    assert _cells(out) == _cells(reference)
    # A kill mid-write may leave a hidden ".NAME.xxxx.tmp" (never a visible torn file).
    assert all(p.name.startswith(".") for p in out.rglob("*.tmp"))


def _mtime(path: Path) -> int:
    try:
        return path.stat().st_mtime_ns
    except FileNotFoundError:
        return 0


def _tensors(path: Path) -> dict[str, Any]:
    with safe_open(str(path), framework="np") as handle:
        return {key: handle.get_tensor(key) for key in handle.keys()}  # noqa: SIM118


def _history(path: Path) -> list[dict[str, Any]]:
    records = [json.loads(line) for line in path.read_text().splitlines()]
    for record in records:
        record.pop("seconds", None)
    return records


@pytest.mark.slow
def test_train_killed_at_several_points_resumes_to_the_same_model(tmp_path: Path) -> None:
    rng = random.Random(SEED + 1)
    print(f"fault seed {SEED} (set ROBUSTSEG_FAULT_SEED to replay)")
    reference, out = tmp_path / "reference", tmp_path / "killed"
    log = tmp_path / "writes.log"
    code, err = _run([*TRAIN_ARGS, "--out", str(reference)], FAULT_LOG=str(log))
    assert code == 0, err
    names = [line.split()[1] for line in log.read_text().splitlines()]
    args = [*TRAIN_ARGS, "--out", str(out)]

    # 1: between writing an epoch's optimizer state and its model checkpoint (epoch 2 or 3,
    # so the folder holds the previous epoch's checkpoint to resume from).
    states = [i + 1 for i, name in enumerate(names) if name.endswith("/last.state.safetensors")]
    assert len(states) == 4
    n = rng.choice(states[1:-1])
    print(f"kill after rename {n} ({names[n - 1]})")
    code, err = _run(args, FAULT_PLAN=f"{n}:after")
    assert _killed(code), err
    check_visible_files(out)
    # The window: the newest optimizer state is one epoch ahead of the model checkpoint.
    last_epoch = read_metadata(out / "last.safetensors")["epoch"]
    assert read_safetensors(out / "last.state.safetensors")[1]["epoch"] == last_epoch + 1
    # 2: right after a new epoch checkpoint appears.
    before = _mtime(out / "last.safetensors")
    proc = _start(args)
    hit = _kill_when(proc, out, lambda: _mtime(out / "last.safetensors") != before)
    print(f"kill when last.safetensors changed: {hit}")
    if not hit:
        _finish(proc)
    check_visible_files(out)
    # 3: right before a random rename of the resumed run.
    n = rng.randint(1, 6)
    print(f"kill before rename {n}")
    _run(args, FAULT_PLAN=f"{n}:before")
    check_visible_files(out)
    # 4: at a random moment.
    _kill_at_random_time(args, out, rng)

    code, err = _run(args)
    assert code == 0, err
    expected, got = _tensors(reference / "last.safetensors"), _tensors(out / "last.safetensors")
    assert expected.keys() == got.keys()
    for key in expected:
        np.testing.assert_allclose(got[key], expected[key], atol=1e-6, err_msg=key)
    best_expected, best_got = (
        _tensors(reference / "best.safetensors"),
        _tensors(out / "best.safetensors"),
    )
    for key in best_expected:
        np.testing.assert_allclose(best_got[key], best_expected[key], atol=1e-6, err_msg=key)
    assert _history(out / "metrics.jsonl") == _history(reference / "metrics.jsonl")
    assert all(p.name.startswith(".") for p in out.rglob("*.tmp"))


# --------------------------------------------------------------------------- full / read-only
def _assert_clean_failure(code: int, err: str, culprit: str, root: Path) -> None:
    assert code == 1, err
    assert "Traceback" not in err, err
    assert "Error: Cannot write" in err and culprit in err, err
    check_visible_files(root)
    assert not [p for p in root.rglob(".*.tmp")], "temporary files left behind"


@pytest.mark.parametrize("n", [1, 4])
@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_disk_full_while_training_is_a_clear_error(tmp_path: Path, n: int) -> None:
    out = tmp_path / "run"
    code, err = _run([*TRAIN_ARGS, "--epochs", "1", "--out", str(out)], FAULT_PLAN=f"{n}:enospc")
    _assert_clean_failure(code, err, str(out), out)
    assert "No space left on device" in err


@pytest.mark.slow  # two bench runs in subprocesses: about 20 s on 2 cores
def test_disk_full_in_the_bench_is_a_clear_error(tmp_path: Path) -> None:
    config = tmp_path / "tiny.toml"
    config.write_text(BENCH_TOML)
    out = tmp_path / "out"
    code, err = _run(["bench", str(config), "--out", str(out), "--no-progress"],
                     FAULT_PLAN="9:enospc")  # fmt: skip
    _assert_clean_failure(code, err, str(out), out)
    # A rerun with space again finishes the grid.
    code, err = _run(["bench", str(config), "--out", str(out), "--no-progress"])
    assert code == 0, err


def _mount_tmpfs(target: Path, options: str) -> bool:
    target.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        return False
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(target)],
                          capture_output=True)  # fmt: skip
    return done.returncode == 0


def _umount(target: Path) -> None:
    subprocess.run(["umount", str(target)], capture_output=True)


@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_real_full_filesystem(tmp_path: Path) -> None:
    small = tmp_path / "small"
    if not _mount_tmpfs(small, "size=1m"):
        pytest.skip("cannot mount a small tmpfs here (needs root); ENOSPC is simulated above")
    try:
        out = small / "run"
        code, err = _run([*TRAIN_ARGS, "--epochs", "1", "--out", str(out)])
        _assert_clean_failure(code, err, str(out), out)
        assert "No space left on device" in err
    finally:
        _umount(small)


@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_read_only_output_directory(tmp_path: Path) -> None:
    locked = tmp_path / "locked"
    mounted = _mount_tmpfs(locked, "ro,size=1m")
    if not mounted:
        locked.mkdir(exist_ok=True)
        locked.chmod(0o555)
        if os.access(locked, os.W_OK):
            pytest.skip("cannot make a read-only directory here")
    try:
        config = tmp_path / "tiny.toml"
        config.write_text(BENCH_TOML)
        for args in (
            [*TRAIN_ARGS, "--epochs", "1", "--out", str(locked / "run")],
            ["bench", str(config), "--out", str(locked / "bench"), "--no-progress"],
        ):
            code, err = _run(args)
            _assert_clean_failure(code, err, str(locked), locked)
    finally:
        if mounted:
            _umount(locked)
        else:
            locked.chmod(0o755)
