"""Safe loading: crafted pickles never run, tampered safetensors are refused by name.

Every loader robustseg has (``load_model``, ``load_state``, ``read_metadata``, the train
resume path, the bench cell cache, ``robustseg eval --checkpoint``, SegFormer's
``pretrained`` directory, the ``transformers``, ``smp`` ``weights=`` and ``torchscript`` model
entries) is handed files crafted to execute code on load; the marker file
that code would write must never appear. Safetensors files with tampered headers, metadata,
shapes and keys must give a :class:`CheckpointError` naming the file (and the key).
"""

from __future__ import annotations

import json
import os
import pickle
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from robustseg import DATASETS, DEFENSES, MODELS
from robustseg.engine import TrainConfig, build_model, train
from robustseg.errors import CheckpointError, ConfigError
from robustseg.models.checkpoint import load_model, load_state, read_metadata, save_model
from robustseg.models.safetensors_file import DIGEST_META_KEY, content_digest
from robustseg.rundir.store import BenchStore

PY = sys.executable


class _Payload:
    """Unpickling this object calls ``exec`` and writes the marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return (exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",))


def _evil_files(folder: Path, marker: Path) -> dict[str, Path]:
    """Pickle-based files that run code when unpickled (torch.save, plain pickle)."""
    folder.mkdir(parents=True, exist_ok=True)
    payload = {"state_dict": {"weight": _Payload(marker)}}
    files = {}
    for suffix in (".pt", ".pth", ".bin", ".ckpt"):
        path = folder / f"model{suffix}"
        torch.save(payload, path)
        files[suffix] = path
    files[".pkl"] = folder / "model.pkl"
    files[".pkl"].write_bytes(pickle.dumps(payload))
    # A pickle named like a safetensors checkpoint, so no loader goes by the suffix only.
    files[".safetensors"] = folder / "disguised.safetensors"
    files[".safetensors"].write_bytes(files[".pt"].read_bytes())
    return files


def _check_payload_works(tmp_path: Path) -> None:
    """The payload really runs when a file is unpickled the unsafe way (so tests can fail)."""
    marker = tmp_path / "control-marker"
    path = _evil_files(tmp_path / "control", marker)[".pt"]
    torch.load(path, weights_only=False)  # the unsafe load, on purpose
    assert marker.read_text() == "pwned"


@pytest.fixture
def evil(tmp_path: Path) -> tuple[dict[str, Path], Path]:
    _check_payload_works(tmp_path)
    marker = tmp_path / "marker"
    return _evil_files(tmp_path / "evil", marker), marker


def tiny(num_classes: int = 2) -> torch.nn.Module:
    return build_model("segformer", variant="tiny", num_classes=num_classes, seed=0)


@pytest.mark.parametrize("suffix", [".pt", ".pth", ".bin", ".ckpt", ".pkl", ".safetensors"])
def test_crafted_pickles_are_refused_without_running(suffix: str, evil) -> None:
    files, marker = evil
    path = files[suffix]
    for load in (
        lambda: load_model(path),
        lambda: load_state(tiny(), path),
        lambda: read_metadata(path),
    ):
        with pytest.raises(CheckpointError) as err:
            load()
        assert path.name in str(err.value)
        assert not marker.exists()


@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_cli_eval_refuses_a_crafted_checkpoint(evil) -> None:
    files, marker = evil
    for suffix in (".pt", ".safetensors"):
        proc = subprocess.run(
            [PY, "-m", "robustseg", "eval", "--checkpoint", str(files[suffix]), "--no-progress"],
            capture_output=True,
            text=True,
            timeout=300,
            env={**os.environ, "ROBUSTSEG_NO_PLUGINS": "1"},
        )
        assert proc.returncode == 1, proc.stderr
        assert "Traceback" not in proc.stderr
        assert "Error:" in proc.stderr and files[suffix].name in proc.stderr
        assert "never unpickles" in proc.stderr  # the hint says why it is refused
        assert not marker.exists()


def test_train_resume_refuses_crafted_files(tmp_path: Path, evil) -> None:
    files, marker = evil
    data = DATASETS.create("synthetic-indoor", split="train", image_size=32, num_items=4)
    config = TrainConfig(epochs=1, batch_size=4, progress=False)
    out = tmp_path / "run"
    train(tiny(), DEFENSES.create("none"), data, config=config, out_dir=out)
    # A crafted optimizer state next to a genuine model checkpoint (a rerun resumes).
    states = list(out.glob("*.state.safetensors"))
    assert states
    for state in states:
        state.write_bytes(files[".pt"].read_bytes())
    with pytest.raises(CheckpointError, match=r"state\.safetensors"):
        train(tiny(), DEFENSES.create("none"), data, config=config, out_dir=out)
    # A crafted model checkpoint.
    (out / "last.safetensors").write_bytes(files[".pt"].read_bytes())
    with pytest.raises(CheckpointError, match=r"last\.safetensors"):
        train(tiny(), DEFENSES.create("none"), data, config=config, out_dir=out)
    assert not marker.exists()


def test_bench_cache_never_unpickles_cells(tmp_path: Path, evil) -> None:
    _, marker = evil
    store = BenchStore(tmp_path / "out")
    store.cells.mkdir(parents=True)
    cell = "0123456789abcdef"
    (store.cells / f"{cell}.json").write_text(json.dumps({"seconds": 1.0, "num_images": 1}))
    np.save(
        store.cells / f"{cell}.npy",
        np.array([_Payload(marker)], dtype=object),
        allow_pickle=True,
    )
    assert store.cell(cell) is None  # an unreadable cell is recomputed, never unpickled
    assert not marker.exists()


def test_segformer_pretrained_directory_with_a_crafted_bin(tmp_path: Path, evil) -> None:
    files, marker = evil
    source = MODELS.create("segformer", variant="tiny", num_classes=2)
    folder = tmp_path / "hf"
    source.net.save_pretrained(folder)
    for weights in folder.glob("*.safetensors"):
        weights.unlink()
    (folder / "pytorch_model.bin").write_bytes(files[".bin"].read_bytes())
    with pytest.raises(CheckpointError, match=r"pretrained") as err:
        MODELS.create("segformer", pretrained=str(folder), num_classes=2)
    assert str(folder) in str(err.value)
    assert not marker.exists()


def test_model_weights_files_with_crafted_pickles(tmp_path: Path, evil) -> None:
    """smp `weights=`, the transformers entry's `.bin` and TorchScript: refused, nothing run."""
    files, marker = evil
    tiny_smp = dict(MODELS.get("smp").tiny_kwargs)
    for suffix in (".pt", ".pth", ".bin", ".ckpt", ".pkl", ".safetensors"):
        with pytest.raises(CheckpointError, match="weights") as err:
            MODELS.create("smp", num_classes=2, weights=str(files[suffix]), **tiny_smp)
        assert files[suffix].name in str(err.value)
    source = MODELS.create("segformer", variant="tiny", num_classes=2)
    folder = tmp_path / "hf-auto"
    source.net.save_pretrained(folder)
    for weights in folder.glob("*.safetensors"):
        weights.unlink()
    (folder / "pytorch_model.bin").write_bytes(files[".bin"].read_bytes())
    with pytest.raises(CheckpointError, match="code execution") as err:
        MODELS.create(
            "transformers", source=str(folder), num_classes=2, mean=[0.5] * 3, std=[0.5] * 3
        )
    assert str(folder) in str(err.value)
    # A pickle named like TorchScript: without the opt-in it is never opened ...
    with pytest.raises(ConfigError, match="trust_code"):
        MODELS.create("torchscript", path=str(files[".pt"]), num_classes=2)
    # ... and with it, torch.jit.load refuses a file that is not TorchScript.
    with pytest.raises(CheckpointError, match="TorchScript"):
        MODELS.create("torchscript", path=str(files[".pt"]), num_classes=2, trust_code=True)
    assert not marker.exists()


# --------------------------------------------------------------------------- tampered files
def _checkpoint(tmp_path: Path) -> tuple[Path, torch.nn.Module]:
    model = tiny()
    return save_model(model, tmp_path / "model.safetensors"), model


def _header(path: Path) -> tuple[dict[str, Any], bytes]:
    raw = path.read_bytes()
    (length,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8 : 8 + length]), raw[8 + length :]


def _write_header(path: Path, header: dict[str, Any], body: bytes) -> None:
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    path.write_bytes(struct.pack("<Q", len(text)) + text + body)


def _forge_digest(path: Path) -> None:
    """Record the digest of the file's content as it now is, as a forger can (a digest
    detects damage, not forgery): the checks behind the digest must refuse the file."""
    header, body = _header(path)
    with safe_open(str(path), framework="pt") as handle:
        pairs = [(key, handle.get_tensor(key)) for key in sorted(handle.keys())]
    meta = header["__metadata__"]
    meta[DIGEST_META_KEY] = content_digest(meta.get("robustseg"), pairs)
    _write_header(path, header, body)


def _tamper_metadata(path: Path, change: Any) -> None:
    header, body = _header(path)
    meta = json.loads(header["__metadata__"]["robustseg"])
    header["__metadata__"]["robustseg"] = json.dumps(change(meta))
    _write_header(path, header, body)
    _forge_digest(path)


def test_truncated_and_garbled_files(tmp_path: Path) -> None:
    path, _ = _checkpoint(tmp_path)
    raw = path.read_bytes()
    cases = {
        "empty": b"",
        "short": raw[:5],
        "header-only": raw[:200],
        "truncated": raw[: len(raw) // 2],
        "length-beyond-file": struct.pack("<Q", len(raw) * 4) + raw[8:],
        "length-huge": struct.pack("<Q", 2**62) + raw[8:],
        "header-not-json": struct.pack("<Q", 16) + b"{not json here!}" + raw[24:],
    }
    for name, data in cases.items():
        bad = tmp_path / f"{name}.safetensors"
        bad.write_bytes(data)
        with pytest.raises(CheckpointError, match=rf"{name}\.safetensors"):
            load_model(bad)
        with pytest.raises(CheckpointError, match=rf"{name}\.safetensors"):
            load_state(tiny(), bad)


def test_tensor_offsets_beyond_the_data(tmp_path: Path) -> None:
    path, _ = _checkpoint(tmp_path)
    header, body = _header(path)
    key = next(k for k in header if k != "__metadata__")
    header[key]["data_offsets"] = [0, len(body) * 10]
    _write_header(path, header, body)
    with pytest.raises(CheckpointError, match=r"model\.safetensors"):
        load_model(path)


def test_tampered_metadata_is_refused_by_name(tmp_path: Path) -> None:
    path, _ = _checkpoint(tmp_path)
    original = path.read_bytes()

    def expect(change: Any, pattern: str) -> None:
        path.write_bytes(original)
        _tamper_metadata(path, change)
        with pytest.raises(CheckpointError, match=pattern) as err:
            load_model(path)
        assert "model.safetensors" in str(err.value)

    # More classes than the weights have: the shape mismatch names the key.
    expect(
        lambda m: {**m, "model": {**m["model"], "kwargs": {"variant": "tiny", "num_classes": 5}}},
        r"shape mismatch.*classifier|classifier.*shape",
    )
    expect(lambda m: {**m, "model": {**m["model"], "name": "no-such-model"}}, "no-such-model")
    expect(
        lambda m: {**m, "model": {**m["model"], "kwargs": {"variant": "tiny", "evil": 1}}},
        "evil",
    )
    expect(lambda m: {**m, "model": "segformer"}, "metadata")
    expect(lambda m: [1, 2, 3], "metadata")
    expect(lambda m: {**m, "model": {**m["model"], "kwargs": "variant=tiny"}}, "build its model")
    # Metadata that is not JSON at all.
    path.write_bytes(original)
    header, body = _header(path)
    header["__metadata__"]["robustseg"] = "{'model': 1"
    _write_header(path, header, body)
    _forge_digest(path)
    with pytest.raises(CheckpointError, match=r"model\.safetensors.*corrupt metadata"):
        load_model(path)


def test_missing_extra_and_reshaped_keys_are_named(tmp_path: Path) -> None:
    model = tiny()
    state = {k: v.clone().contiguous() for k, v in model.state_dict().items()}
    first = next(iter(state))
    cases = {
        "missing": ({k: v for k, v in state.items() if k != first}, rf"missing.*{first}"),
        "extra": ({**state, "backdoor.weight": torch.zeros(3)}, r"unexpected.*backdoor\.weight"),
        "reshaped": (
            {**state, first: torch.zeros(state[first].numel() + 1)},
            rf"shape.*{first}",
        ),
        "retyped": ({**state, first: state[first].to(torch.int32)}, rf"{first}: .*dtype"),
    }
    for name, (tensors, pattern) in cases.items():
        path = tmp_path / f"{name}.safetensors"
        save_file(tensors, str(path))
        with pytest.raises(CheckpointError, match=pattern) as err:
            load_state(tiny(), path)
        assert f"{name}.safetensors" in str(err.value)
    # Another float precision is the same checkpoint: cast on load, as load_state_dict does.
    path = tmp_path / "double.safetensors"
    save_file({k: v.double() if v.is_floating_point() else v for k, v in state.items()}, str(path))
    again = tiny()
    load_state(again, path)
    assert torch.equal(again.state_dict()[first], state[first])


# --------------------------------------------------------------------------- plugins
@pytest.mark.slow
def test_robustseg_plugins_shows_what_would_run(tmp_path: Path) -> None:
    from plugin_fixture import install_broken_plugin

    site = install_broken_plugin(tmp_path / "site")

    def cli(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
        environ = {**os.environ, "PYTHONPATH": str(site), **env}
        if "ROBUSTSEG_NO_PLUGINS" not in env:
            environ.pop("ROBUSTSEG_NO_PLUGINS", None)
        return subprocess.run(
            [PY, "-m", "robustseg", *args], capture_output=True, text=True, env=environ, timeout=300
        )

    def statuses(proc: subprocess.CompletedProcess[str]) -> dict[str, str]:
        assert proc.returncode == 0, proc.stderr
        rows = [line.split("\t") for line in proc.stdout.splitlines() if "\t" in line]
        return {row[1]: row[4] for row in rows}

    one_off = cli("plugins", ROBUSTSEG_DISABLE_PLUGINS="robustseg.attacks:fixture-ok")
    found = statuses(one_off)
    assert found["fixture-ok"] == "disabled" and found["fixture-broken"] == "broken"
    assert "Disabled by ROBUSTSEG_DISABLE_PLUGINS" in one_off.stdout
    all_off = cli("plugins", ROBUSTSEG_NO_PLUGINS="1")
    found = statuses(all_off)
    # Listed, but never imported: the broken one shows no import error.
    assert found["fixture-ok"] == found["fixture-broken"] == found["fixture-syntax"] == "disabled"
    assert "ModuleNotFoundError" not in all_off.stdout and "autoload is off" in all_off.stdout
    listing = cli("list", "attacks", ROBUSTSEG_NO_PLUGINS="1")
    assert listing.returncode == 0 and "fixture-ok" not in listing.stdout
    assert "fixture-ok" in cli("list", "attacks").stdout
