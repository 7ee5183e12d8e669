"""The deployed-model loop on CamVid, measured: ONNX in, as-is on the runtime, fine-tune, export.

The "deployed model" is the undefended (``none``) SegFormer-B0 of the CamVid fine-tuning
run (``benchmarks/camvid_finetune.toml``). Stages (each skips what already exists, so a
rerun resumes):

1. ``deploy``: the team's files, made as a team's own pipeline would (not robustseg's
   exporter): the transformers network exported with plain ``torch.onnx.export`` (its
   input normalised), then ``onnxruntime.quantization`` dynamic and static (QDQ, 32 CamVid
   training images) INT8 copies; prints each file's agreement with torch on 8 test images.
2. ``asis``: ``robustseg bench`` of the torch checkpoint, the float file and the INT8 files
   as they are (``as-is``), scored on onnxruntime.
3. ``finetune``: the float file fine-tuned with ``at`` and ``hidden-at``, each best
   checkpoint exported (float + INT8 dynamic) by the bench's ``export`` key.
4. ``shipped``: the exported files of stage 3 as they are, scored on onnxruntime.
5. ``table``: Markdown tables of the three results.

Usage (from the repository root; docs/deployed.md has the measured tables)::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/onnx_end_to_end.py all
    .venv/bin/python benchmarks/onnx_end_to_end.py table
    .venv/bin/python benchmarks/onnx_end_to_end.py all --work /tmp/e2e --smoke   # a tiny run
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
MAIN = Path("/work/main") if Path("/work/main/robustseg-runs").is_dir() else ROOT
FINETUNE_RUN = MAIN / "robustseg-runs" / "camvid-finetune"
DATA_ROOT = (MAIN / ".." / "shared" / "data" / "camvid").resolve()
IMAGE_SIZE = (96, 128)
DYNAMIC = {0: "batch", 2: "height", 3: "width"}
STAGES = ("deploy", "asis", "finetune", "shipped", "table")


def _settings(smoke: bool) -> dict[str, Any]:
    """The bench settings shared by the stages (``smoke``: a tiny run of the same shape)."""
    if smoke:
        return {"max_train_items": 32, "max_test_items": 8, "eps": [0, 0.01], "steps": 2,
                "epochs": 1, "calibration": 8, "agreement": 4}  # fmt: skip
    return {"max_train_items": 160, "max_test_items": 48, "eps": [0, 0.005, 0.01, 0.05],
            "steps": 10, "epochs": 3, "calibration": 32, "agreement": 8}  # fmt: skip


# ----------------------------------------------------------------------------- deploy


class _Logits(nn.Module):
    """The transformers network as a team exports it: normalised images in, logits out."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """Logits at 1/4 of the input's size."""
        logits: torch.Tensor = self.net(pixel_values=pixel_values, return_dict=True).logits
        return logits


def _none_checkpoint() -> Path:
    results = json.loads((FINETUNE_RUN / "results.json").read_text())
    (record,) = [t for t in results["trainings"] if t["defense"] == "none"]
    return FINETUNE_RUN / record["checkpoint"]


def _camvid(split: str, count: int) -> torch.Tensor:
    """The first ``count`` images of a CamVid split in [0, 1], at the benches' size."""
    from robustseg.datasets import CamVid

    data = CamVid(split, root=DATA_ROOT, mode="binary", image_size=IMAGE_SIZE)
    return torch.stack([data[i][0] for i in range(count)])


def _normalise(model: Any, x01: torch.Tensor) -> torch.Tensor:
    return (x01 - model.mean) / model.std


def _export_float(net: nn.Module, out: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer and deprecation warnings
        torch.onnx.export(
            _Logits(net).eval(), (torch.rand(1, 3, *IMAGE_SIZE),), str(out), dynamo=False,
            opset_version=17, input_names=["pixel_values"], output_names=["logits"],
            dynamic_axes={"pixel_values": DYNAMIC, "logits": DYNAMIC},
        )  # fmt: skip


class _Calibration:
    """onnxruntime's CalibrationDataReader over normalised CamVid training images."""

    def __init__(self, images: torch.Tensor) -> None:
        self._items = iter([{"pixel_values": image[None].numpy()} for image in images])

    def get_next(self) -> dict[str, np.ndarray] | None:
        """The next calibration batch, or ``None`` when done."""
        return next(self._items, None)


def _quantize(float_file: Path, out: Path, mode: str, calibration: torch.Tensor) -> None:
    from onnxruntime import quantization as q

    if mode == "dynamic":
        q.quantize_dynamic(str(float_file), str(out), weight_type=q.QuantType.QInt8)
    else:
        q.quantize_static(
            str(float_file), str(out), _Calibration(calibration),
            quant_format=q.QuantFormat.QDQ, activation_type=q.QuantType.QInt8,
            weight_type=q.QuantType.QInt8,
        )  # fmt: skip


def _agreement(file: Path, net: nn.Module, x: torch.Tensor) -> dict[str, float]:
    """Argmax agreement and largest logit difference of onnxruntime on ``file`` vs torch."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(file), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        reference = _Logits(net).eval()(x).numpy()
    got = session.run(["logits"], {"pixel_values": x.numpy()})[0]
    same = (got.argmax(1) == reference.argmax(1)).mean()
    return {"argmax_agreement": float(same), "max_abs_diff": float(np.abs(got - reference).max())}


def deploy(work: Path, settings: dict[str, Any]) -> None:
    """Write deployed.onnx and its INT8 copies (what exists is kept); print agreements."""
    from robustseg.models.checkpoint import load_model

    model, _ = load_model(_none_checkpoint())
    model.eval()
    net = model.net  # SegformerForSemanticSegmentation: normalised images in
    files = {"float": work / "deployed.onnx", "dynamic": work / "deployed.int8-dynamic.onnx",
             "static": work / "deployed.int8-static.onnx"}  # fmt: skip
    if not files["float"].is_file():
        _export_float(net, files["float"])
    calibration = _normalise(model, _camvid("train", settings["calibration"]))
    for mode in ("dynamic", "static"):
        if not files[mode].is_file():
            _quantize(files["float"], files[mode], mode, calibration)
    test = _normalise(model, _camvid("test", settings["agreement"]))
    report = {kind: _agreement(file, net, test) for kind, file in files.items()}
    (work / "deploy.json").write_text(json.dumps(
        {"checkpoint": str(_none_checkpoint()), "mean": model.mean.flatten().tolist(),
         "std": model.std.flatten().tolist(), "agreement": report}, indent=1))  # fmt: skip
    for kind, numbers in report.items():
        print(f"{files[kind].name}: onnxruntime vs torch on {len(test)} test images: "
              f"argmax agreement {numbers['argmax_agreement']:.4f}, "
              f"max |logit diff| {numbers['max_abs_diff']:.2e}")  # fmt: skip


# ----------------------------------------------------------------------------- benches


def _toml_key(key: str) -> str:
    return key if key.replace("_", "").replace("-", "").isalnum() else json.dumps(key)


def _toml_value(value: Any) -> str:
    if isinstance(value, dict):
        pairs = (f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items())
        return "{ " + ", ".join(pairs) + " }"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    return repr(value)


def _bench_config(out: Path, settings: dict[str, Any], **keys: Any) -> str:
    """A bench config: the camvid_finetune dataset settings, PGD, and ``keys``."""
    base = {
        "out": str(out), "dataset": "camvid", "data_root": str(DATA_ROOT),
        "image_size": list(IMAGE_SIZE), "max_train_items": settings["max_train_items"],
        "max_test_items": settings["max_test_items"], "eps": settings["eps"],
        "epochs": settings["epochs"], "seed": 0, "eval_batch_size": 16,
        "dataset_args": {"mode": "binary"},
        "train": {"batch_size": 16, "lr": 0.01, "weight_decay": 5e-4, "patience": 3},
        "attacks": [{"name": "pgd", "args": {"steps": settings["steps"]}}],
    }  # fmt: skip
    base.update(keys)
    return "\n".join(f"{key} = {_toml_value(value)}" for key, value in base.items()) + "\n"


def _deployed(work: Path) -> dict[str, Any]:
    return json.loads((work / "deploy.json").read_text())


def _norm(work: Path) -> dict[str, list[float]]:
    """The deployed file's normalisation (the checkpoint's mean / std), as an entry's args."""
    return {k: [round(v, 6) for v in _deployed(work)[k]] for k in ("mean", "std")}


def _onnx(label: str, path: Path, **args: Any) -> dict[str, Any]:
    return {"name": "onnx", "label": label, "args": {"path": str(path), **args}}


def _asis_models(work: Path) -> list[dict[str, Any]]:
    norm = _norm(work)
    runtime = {"score_with": "onnxruntime", **norm}
    return [
        {"name": "checkpoint", "label": "torch", "args": {"path": str(_none_checkpoint())}},
        _onnx("onnx-float", work / "deployed.onnx", **runtime),
        _onnx("onnx-int8-dynamic", work / "deployed.int8-dynamic.onnx", **runtime),
        _onnx("onnx-int8-dynamic-floatgrad", work / "deployed.int8-dynamic.onnx",
              gradient_source=str(work / "deployed.onnx"), **runtime),
        _onnx("onnx-int8-static", work / "deployed.int8-static.onnx", **runtime),
    ]  # fmt: skip


#: The converted float graph's encoder stage outputs (NCHW, after each stage's LayerNorm and
#: reshape) and the decoder's fused features, for ``hidden-at`` (module names of the converted
#: graph: the exported module's attribute ``net``, then the transformers names).
STAGE_ALIASES = {
    **{f"encoder.stage{i + 1}": f"net/segformer/stages/{i}/Transpose" for i in range(4)},
    "decoder": "net/decode_head/activation/Relu",
}


def _run_bench(work: Path, name: str, text: str) -> None:
    """``robustseg bench`` on the config ``text`` (written to ``work/name.toml``)."""
    out = work / name
    results = out / "results.json"
    if results.is_file() and json.loads(results.read_text()).get("complete"):
        print(f"{name}: {results} is complete, skipped")
        return
    config = work / f"{name}.toml"
    config.write_text(text)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1",
           "PYTHONPATH": str(ROOT)}  # fmt: skip
    start = time.perf_counter()
    command = [sys.executable, "-m", "robustseg", "bench", str(config), "--no-progress"]
    command.append("--overwrite")  # the script's config replaces an earlier one (a --smoke)
    subprocess.run(command, check=True, env=env, cwd=ROOT)
    print(f"{name}: {time.perf_counter() - start:.0f} s")


def asis(work: Path, settings: dict[str, Any]) -> None:
    """The deployed files as they are, scored on onnxruntime, beside the torch checkpoint."""
    text = _bench_config(work / "asis", settings, defenses=["as-is"], models=_asis_models(work))
    _run_bench(work, "asis", text)


def finetune(work: Path, settings: dict[str, Any]) -> None:
    """The float file fine-tuned with at and hidden-at; each best checkpoint exported."""
    norm = _norm(work)
    model = _onnx("deployed", work / "deployed.onnx", layer_aliases=STAGE_ALIASES, **norm)
    text = _bench_config(
        work / "finetune", settings, defenses=["at", "hidden-at"], models=[model],
        export={"int8": "dynamic"},
    )  # fmt: skip
    _run_bench(work, "finetune", text)


def _exports(work: Path) -> dict[str, Path]:
    results = json.loads((work / "finetune" / "results.json").read_text())
    files = {}
    for record in results["trainings"]:
        export = record["export"]
        files[f"{record['defense']}-float"] = work / "finetune" / export["path"]
        files[f"{record['defense']}-int8"] = work / "finetune" / export["int8"]["path"]
    return files


def shipped(work: Path, settings: dict[str, Any]) -> None:
    """The exported files of ``finetune`` as they are, scored on onnxruntime."""
    models = [_onnx(label, path, score_with="onnxruntime")
              for label, path in _exports(work).items()]  # fmt: skip
    text = _bench_config(work / "shipped", settings, defenses=["as-is"], models=models)
    _run_bench(work, "shipped", text)


# ----------------------------------------------------------------------------- tables


def _score_table(results: dict[str, Any], title: str) -> list[str]:
    lines = [f"**{title}**", "",
             "| model entry | defense | eps | torch-scored mIoU | runtime-scored mIoU | "
             "runtime - torch |", "|---|---|---|---|---|---|"]  # fmt: skip
    for cell in results["cells"]:
        if cell.get("attack") != "pgd":  # PGD's cells: the clean one (eps 0) and its attacks
            continue
        torch_miou = (cell.get("torch_scores") or {}).get("miou", cell["miou"])
        runtime = cell["miou"] if cell.get("scored_with") else None
        diff = cell.get("runtime_minus_torch")
        lines.append(
            f"| {cell['model']} | {cell['defense']} | {cell['eps']:g} | {torch_miou:.4f} | "
            f"{'-' if runtime is None else f'{runtime:.4f}'} | "
            f"{'-' if diff is None else f'{diff:+.4f}'} |"
        )
    return lines


def _matrix_table(results: dict[str, Any]) -> list[str]:
    """Entries as rows, eps as columns: the runtime-scored mIoU (torch-scored without one)."""
    cells = [c for c in results["cells"] if c.get("attack") == "pgd"]
    eps = sorted({c["eps"] for c in cells})
    rows: dict[str, dict[float, float]] = {}
    for cell in cells:
        rows.setdefault(f"{cell['model']} / {cell['defense']}", {})[cell["eps"]] = cell["miou"]
    lines = ["| mIoU (PGD) | " + " | ".join("clean" if e == 0 else f"{e:g}" for e in eps) + " |",
             "|---|" + "---:|" * len(eps)]  # fmt: skip
    for row, values in rows.items():
        lines.append(f"| {row} | " + " | ".join(f"{values[e]:.3f}" for e in eps) + " |")
    return lines


def _parity_table(results: dict[str, Any]) -> list[str]:
    """The parity check each onnx entry recorded (its training's ``model_info``)."""
    lines = ["| model entry | quantized | gradients from | max abs logit diff | argmax agreement "
             "| limit |", "|---|---|---|---:|---:|---|"]  # fmt: skip
    for record in results["trainings"]:
        info = record.get("model_info") or {}
        parity = info.get("parity")
        if not parity:
            continue
        source = Path(info["gradient_source"]).name if info.get("gradient_source") else "itself"
        limit = (f"agreement >= {parity['parity_agreement']}" if parity.get("parity_agreement")
                 else f"diff <= {parity['parity_tolerance']}")  # fmt: skip
        lines.append(
            f"| {record['model']} | {info.get('quantized')} | {source} | "
            f"{parity['max_abs_logit_diff']:.2e} | {parity['argmax_agreement']:.4f} | {limit} |"
        )
    return lines


def _export_table(results: dict[str, Any]) -> list[str]:
    """The bench's exports of each training (float against torch, INT8 against float)."""
    lines = ["| training | file | against | max abs logit diff | argmax agreement | probes |",
             "|---|---|---|---:|---:|---|"]  # fmt: skip
    for record in results["trainings"]:
        export = record.get("export") or {}
        for item, against in ((export, "torch"), (export.get("int8") or {}, "float file")):
            parity = item.get("parity")
            if parity:
                lines.append(
                    f"| {record['defense']} | {Path(item['path']).name} | {against} | "
                    f"{parity['max_abs_diff']:.2e} | {parity['argmax_agreement']:.4f} | "
                    f"{parity['probes']} |"
                )
    return lines


def table(work: Path, settings: dict[str, Any]) -> None:
    """Print the Markdown tables of the three benches and the deploy agreements."""
    deployed = _deployed(work)
    print("**deploy: onnxruntime vs torch**", "", "| file | argmax agreement | max abs diff |",
          "|---|---|---|", sep="\n")  # fmt: skip
    for kind, numbers in deployed["agreement"].items():
        print(f"| {kind} | {numbers['argmax_agreement']:.4f} | {numbers['max_abs_diff']:.2e} |")
    for name in ("asis", "finetune", "shipped"):
        path = work / name / "results.json"
        if not path.is_file():
            print(f"\n({name}: no results yet)")
            continue
        results = json.loads(path.read_text())
        seconds = (results.get("seconds") or {}).get("total")
        title = (f"{name} ({settings['max_test_items']} test images, PGD-{settings['steps']}, "
                 f"{seconds and round(seconds)} s)")  # fmt: skip
        print("", f"**{title}**", "", *_matrix_table(results), sep="\n")
        print("", *_score_table(results, f"{name}: torch- and runtime-scored"), sep="\n")
        if any(record.get("export") for record in results["trainings"]):
            print("", f"**{name}: exports**", "", *_export_table(results), sep="\n")
        parity = _parity_table(results)
        if len(parity) > 2:
            print("", f"**{name}: parity recorded (model_info)**", "", *parity, sep="\n")


def main(argv: list[str] | None = None) -> None:
    """Run a stage, or all of them in order."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage", choices=[*STAGES, "all"])
    parser.add_argument("--work", type=Path, default=MAIN / "robustseg-runs" / "onnx-e2e")
    parser.add_argument("--smoke", action="store_true", help="a tiny run of the same stages")
    args = parser.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    settings = _settings(args.smoke)
    for stage in STAGES if args.stage == "all" else (args.stage,):
        start = time.perf_counter()
        globals()[stage](args.work, settings)
        print(f"[{stage}] {time.perf_counter() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()
