"""Digests of the files robustseg writes, checked where they are read.

Bit rot in a bench checkpoint was scored as if it were the trained model, and a hand-edited
cell record went into results.json as it was. Now every file robustseg writes records a
digest: a damaged, edited or unverifiable cache entry is warned about and computed again
(the results equal those of an undamaged run); a damaged file given by the user is one
clear error naming it; files written before digests were recorded still load.
"""

from __future__ import annotations

import json
import logging
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_exit import cli_exit_code as exit_code
from safetensors.torch import load_file, save_file

from robustseg import ATTACKS, MODELS
from robustseg._atomic import json_text
from robustseg.attacks import FittedAttack, load_fitted
from robustseg.attacks.fitted_files import sidecar_path
from robustseg.bench import BenchConfig, ComponentSpec, run_bench
from robustseg.errors import CheckpointError, ConfigError
from robustseg.models.build import build_model
from robustseg.models.checkpoint import load_model, load_state, read_metadata, save_model
from robustseg.rundir.results import BenchResults


def grid(out: Path) -> BenchConfig:
    """One training (none) x 3 cells: clean, fgsm (the gallery cell), universal (fitted)."""
    return BenchConfig(
        out=out,
        image_size=32,
        max_train_items=8,
        max_test_items=5,
        epochs=1,
        models=(ComponentSpec("segformer", {"variant": "tiny"}),),
        defenses=(ComponentSpec("none"),),
        attacks=(ComponentSpec("fgsm"), ComponentSpec("universal", {"steps": 1})),
        eps=(0.0, 0.02),
        dataset_args={"num_items": 8},
        train={"batch_size": 4, "lr": 0.05},
        eval_batch_size=5,
    )


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> BenchResults:
    return run_bench(grid(tmp_path_factory.mktemp("reference") / "out"), progress=False)


def copy_of(reference: BenchResults, tmp_path: Path) -> Path:
    """A copy of the reference run's directory (a copied run is the same run)."""
    out = tmp_path / "out"
    shutil.copytree(reference.config["out"], out)
    return out


def cell_hash(results: BenchResults, attack: str, eps: float) -> str:
    family = "universal" if attack == "universal" else "lp"
    cell = results.family_cell("segformer", "none", attack, family, eps)
    assert cell is not None
    return cell.cell_hash


def scores(results: BenchResults) -> dict[str, tuple[float, int, float]]:
    return {c.key: (c.miou, c.num_images, c.mean_image_miou) for c in results.cells}


def rerun(out: Path, caplog: pytest.LogCaptureFixture) -> BenchResults:
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        return run_bench(grid(out), progress=False)


def assert_same_results(results: BenchResults, reference: BenchResults, out: Path) -> None:
    assert results.missing == []
    assert scores(results) == scores(reference)
    written = BenchResults.load(out / "results.json")
    assert scores(written) == scores(reference)
    ref_cells = Path(reference.config["out"]) / "cache" / "cells"
    for npy in ref_cells.glob("*.npy"):
        np.testing.assert_array_equal(np.load(out / "cache" / "cells" / npy.name), np.load(npy))


def flip(path: Path, count: int = 1000) -> None:
    """XOR ``count`` bytes in the middle of a safetensors file's tensor data."""
    raw = bytearray(path.read_bytes())
    (header,) = struct.unpack("<Q", raw[:8])
    data = 8 + header
    assert len(raw) - data > count
    start = data + (len(raw) - data - count) // 2
    raw[start : start + count] = bytes(b ^ 0x5A for b in raw[start : start + count])
    path.write_bytes(bytes(raw))


def warned(caplog: pytest.LogCaptureFixture, path: str, what: str) -> bool:
    return any(path in r.getMessage() and what in r.getMessage() for r in caplog.records)


MISMATCH = "does not match its recorded digest"
#: The keys of a record's own digest and of a cell record's file digests.
DIGEST_KEY, FILES_KEY = "record_sha256", "file_sha256"


# --------------------------------------------------------------------------- the scheme
def test_a_record_carries_its_own_digest() -> None:
    from robustseg._digest import Verdict, record_verdict, sign

    record = sign({"num_images": 6, "miou": float("nan"), "eps": (0.0, 0.02)})
    assert record_verdict(json.loads(json_text(record))) is Verdict.INTACT  # NaN -> null
    assert record_verdict({**record, "num_images": 7}) is Verdict.MISMATCH
    assert record_verdict({**record, "added": 1}) is Verdict.MISMATCH
    unsigned = {k: v for k, v in record.items() if k != DIGEST_KEY}
    assert record_verdict(unsigned) is Verdict.UNRECORDED


def test_a_file_is_hashed_once_per_version(tmp_path: Path) -> None:
    from robustseg._digest import once_per_version

    path = tmp_path / "file.bin"
    path.write_bytes(b"one")
    calls: list[bytes] = []

    def compute() -> bytes:
        calls.append(path.read_bytes())
        return calls[-1]

    assert once_per_version(path, "test", compute) == b"one"
    assert once_per_version(path, "test", compute) == b"one"
    assert len(calls) == 1
    path.write_bytes(b"two")  # a new version (another size)
    assert once_per_version(path, "test", compute) == b"two"
    assert len(calls) == 2


# --------------------------------------------------------------------------- the bench cache
def test_flipped_bytes_in_a_bench_checkpoint_are_trained_again(
    reference: BenchResults, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    out = copy_of(reference, tmp_path)
    (train_dir,) = (out / "cache" / "train").iterdir()
    flip(train_dir / "best.safetensors")
    # A cell that needs the model: it must be scored with the retrained weights.
    (out / "cache" / "cells" / f"{cell_hash(reference, 'fgsm', 0.02)}.json").unlink()
    results = rerun(out, caplog)
    where = f"cache/train/{train_dir.name}/best.safetensors {MISMATCH}"
    assert warned(caplog, where, "so it is trained again")
    assert_same_results(results, reference, out)
    load_model(train_dir / "best.safetensors")  # the retrained checkpoint verifies


def test_a_hand_edited_cell_record_is_evaluated_again(
    reference: BenchResults, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    out = copy_of(reference, tmp_path)
    clean = cell_hash(reference, "fgsm", 0.0)  # the clean cell
    path = out / "cache" / "cells" / f"{clean}.json"
    record = json.loads(path.read_text())
    record["num_images"] = 99
    path.write_text(json.dumps(record, indent=2))
    results = rerun(out, caplog)
    assert warned(caplog, f"cache/cells/{clean}.json {MISMATCH}", "evaluated again")
    assert_same_results(results, reference, out)
    written = json.loads((out / "results.json").read_text())
    assert {c["num_images"] for c in written["cells"]} == {5}


def _edit_npy(out: Path, reference: BenchResults) -> tuple[str, str]:
    name = f"{cell_hash(reference, 'fgsm', 0.02)}.npy"
    path = out / "cache" / "cells" / name
    matrices = np.load(path)
    np.save(path, matrices[:, ::-1].copy())  # a valid .npy with other matrices
    return f"cache/cells/{name} {MISMATCH}", "evaluated again"


def _edit_gallery(out: Path, reference: BenchResults) -> tuple[str, str]:
    name = f"{cell_hash(reference, 'fgsm', 0.02)}.gallery.npz"
    path = out / "cache" / "cells" / name
    with np.load(path) as stored:
        arrays = {k: stored[k] for k in stored.files}
    arrays["adv_miou"] = arrays["adv_miou"] + 0.5  # the recorded digest kept
    with open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    return f"gallery cache/cells/{name} {MISMATCH}", "not used"


def _universal_files(out: Path, reference: BenchResults) -> tuple[str, Path]:
    universal = cell_hash(reference, "universal", 0.02)
    (out / "cache" / "cells" / f"{universal}.json").unlink()  # evaluated again: state read
    return universal, out / "cache" / "cells" / f"{universal}.fitted.safetensors"


def _edit_fitted_state(out: Path, reference: BenchResults) -> tuple[str, str]:
    universal, path = _universal_files(out, reference)
    tensors = load_file(str(path))
    save_file({k: v + 0.001 for k, v in tensors.items()}, str(path))
    return f"cache/cells/{universal}.fitted.safetensors {MISMATCH}", "fitted again"


def _edit_fitted_sidecar(out: Path, reference: BenchResults) -> tuple[str, str]:
    universal, path = _universal_files(out, reference)
    sidecar = sidecar_path(path)
    record = json.loads(sidecar.read_text())
    record["fit"]["images"] = 1000
    sidecar.write_text(json.dumps(record))
    return f"cache/cells/{universal}.fitted.json {MISMATCH}", "fitted again"


def _damage_universal_png(out: Path, reference: BenchResults) -> tuple[str, str]:
    name = f"{cell_hash(reference, 'universal', 0.02)}.universal.png"
    path = out / "cache" / "cells" / name
    raw = bytearray(path.read_bytes())
    raw[-40] ^= 0xFF
    path.write_bytes(bytes(raw))
    return f"cache/cells/{name} {MISMATCH}", "evaluated again"


def _edit_done_json(out: Path, reference: BenchResults) -> tuple[str, str]:
    (done,) = (out / "cache" / "train").glob("*/done.json")
    record = json.loads(done.read_text())
    record["best_val_miou"] = 0.99
    done.write_text(json.dumps(record))
    return f"cache/train/{done.parent.name}/done.json {MISMATCH}", "trained again"


def _unsigned_cell(out: Path, reference: BenchResults) -> tuple[str, str]:
    name = f"{cell_hash(reference, 'fgsm', 0.02)}.json"
    path = out / "cache" / "cells" / name
    record = json.loads(path.read_text())
    del record[DIGEST_KEY], record[FILES_KEY]  # as written before digests were recorded
    path.write_text(json.dumps(record))
    return f"cache/cells/{name} has no recorded digest", "evaluated again"


DAMAGE = {
    "npy": _edit_npy,
    "gallery": _edit_gallery,
    "fitted-state": _edit_fitted_state,
    "fitted-sidecar": _edit_fitted_sidecar,
    "universal-png": _damage_universal_png,
    "done-json": _edit_done_json,
    "cell-without-digest": _unsigned_cell,
}


@pytest.mark.parametrize("kind", DAMAGE)
def test_a_damaged_cache_entry_is_computed_again(
    kind: str, reference: BenchResults, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    out = copy_of(reference, tmp_path)
    where, consequence = DAMAGE[kind](out, reference)
    results = rerun(out, caplog)
    assert warned(caplog, where, consequence), caplog.text
    assert len([r for r in caplog.records if where in r.getMessage()]) == 1  # said once
    assert_same_results(results, reference, out)
    assert [t.best_val_miou for t in results.trainings] == [
        t.best_val_miou for t in reference.trainings
    ]
    ref_cells = Path(reference.config["out"]) / "cache" / "cells"
    for file in [*ref_cells.glob("*.png"), *ref_cells.glob("*.fitted.json")]:
        assert (out / "cache" / "cells" / file.name).read_bytes() == file.read_bytes()
    for gallery in ref_cells.glob("*.gallery.npz"):
        with np.load(gallery) as want, np.load(out / "cache" / "cells" / gallery.name) as got:
            for key in want.files:
                np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    again = rerun(out, caplog)  # now intact: nothing is said or computed
    assert not caplog.records and scores(again) == scores(reference)


# --------------------------------------------------------------------------- files of the user
def tiny() -> torch.nn.Module:
    return build_model("segformer", variant="tiny", num_classes=2, seed=0).eval()


def test_a_damaged_checkpoint_given_by_the_user_is_refused_by_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = save_model(tiny(), tmp_path / "model.safetensors")
    flip(path)
    loads = {
        "load_model": lambda: load_model(path),
        "load_state": lambda: load_state(tiny(), path),
        "read_metadata": lambda: read_metadata(path),
        "checkpoint entry": lambda: MODELS.create("checkpoint", path=str(path)),
    }
    for name, load in loads.items():
        with pytest.raises(CheckpointError, match=f"model.safetensors' {MISMATCH}") as err:
            load()
        assert str(path) in str(err.value), name
    argv = ["eval", "--checkpoint", str(path), "--no-progress", "--dataset-arg", "num_items=2"]
    assert exit_code([*argv, "--image-size", "32", "--eps", "0"]) == 1
    error = [line for line in capsys.readouterr().err.splitlines() if line.startswith("Error:")]
    assert len(error) == 1 and str(path.name) in error[0] and MISMATCH in error[0]


def test_an_edited_checkpoint_header_is_refused(tmp_path: Path) -> None:
    path = save_model(tiny(), tmp_path / "model.safetensors")
    raw = path.read_bytes()
    edited = raw.replace(b'\\"num_classes\\": 2', b'\\"num_classes\\": 3', 1)
    assert edited != raw and len(edited) == len(raw)
    path.write_bytes(edited)
    with pytest.raises(CheckpointError, match=MISMATCH):
        load_model(path)


def _fitted(tmp_path: Path) -> tuple[FittedAttack, Path]:
    attack = ATTACKS.create("universal", eps=0.02, steps=1, seed=0)
    assert isinstance(attack, FittedAttack)
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(2, 3, 32, 32, generator=gen)
    labels = torch.randint(0, 2, (2, 32, 32), generator=gen)
    attack.fit(tiny(), [(images, labels)])
    return attack, attack.save(tmp_path / "universal.safetensors")


def test_a_damaged_fitted_state_given_by_the_user_is_refused_by_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    attack, path = _fitted(tmp_path)
    sidecar = sidecar_path(path)
    record = json.loads(sidecar.read_text())
    sidecar.write_text(json.dumps({**record, "fit": {**record["fit"], "steps": 50}}))
    for load in (lambda: load_fitted(path), lambda: attack.load(path)):
        with pytest.raises(ConfigError, match=f"universal.json of the fitted state .* {MISMATCH}"):
            load()
    argv = [
        "attack", "--model", "segformer", "--model-arg", "variant=tiny",
        "--dataset", "synthetic-indoor", "--dataset-arg", "image_size=32",
        "--dataset-arg", "num_items=2", "--num-images", "2", "--attack", "universal",
        "--fitted", str(path), "--out", str(tmp_path / "attacked"), "--no-progress",
    ]  # fmt: skip
    assert exit_code(argv) == 1
    error = [line for line in capsys.readouterr().err.splitlines() if line.startswith("Error:")]
    assert len(error) == 1 and "universal.json" in error[0] and MISMATCH in error[0]
    sidecar.write_text(json.dumps(record))
    tensors = load_file(str(path))
    save_file({k: -v for k, v in tensors.items()}, str(path))
    with pytest.raises(ConfigError, match=r"universal\.safetensors does not match the digest"):
        load_fitted(path)


# --------------------------------------------------------------------------- older files
def test_files_written_before_digests_still_load(tmp_path: Path) -> None:
    model = tiny()
    path = save_model(model, tmp_path / "model.safetensors")
    meta = read_metadata(path)
    old = tmp_path / "old.safetensors"
    save_file(dict(model.state_dict()), str(old), metadata={"robustseg": json_text(meta)})
    again, old_meta = load_model(old)
    assert old_meta == meta
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(again(x), model(x))
    attack, state = _fitted(tmp_path)
    sidecar = sidecar_path(state)
    record = json.loads(sidecar.read_text())
    del record[DIGEST_KEY]  # a sidecar of before
    sidecar.write_text(json.dumps(record))
    assert load_fitted(state).fit_digest() == attack.fit_digest()
