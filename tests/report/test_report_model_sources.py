"""The reports say, per onnx entry, where its gradients and scores come from (model_info)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from report_factory import component, make_results
from report_page import parse

from robustseg.report import matrix_markdown, write_report
from robustseg.report.model_sources import model_sources, source_line
from robustseg.rundir.results import BenchResults

FLOAT = "a" * 64
INT8 = "b" * 64


def _info(path: str, sha: str, **changes: Any) -> dict[str, Any]:
    return {
        "path": path,
        "sha256": sha,
        "quantized": False,
        "gradient_source": None,
        "score_with": None,
        "parity": {"max_abs_logit_diff": 3.2e-06, "argmax_agreement": 1.0},
        **changes,
    }


def _results() -> BenchResults:
    models = (component("onnx", "deployed"), component("onnx", "int8"), component("segformer"))
    scores = {(m["label"], "as-is", "pgd", 0.0): 0.8 for m in models}
    results = make_results(scores, models=models, defenses=(component("as-is"),))
    infos = {
        "deployed": _info("/data/robot.onnx", FLOAT, score_with="onnxruntime"),
        "int8": _info(
            "/data/robot.int8.onnx",
            INT8,
            quantized=True,
            parity={"max_abs_logit_diff": 0.41, "argmax_agreement": 0.9712},
        ),
    }
    for training in results.trainings:
        training.model_info = infos.get(training.model)
    return results


def test_each_onnx_entry_has_one_line() -> None:
    rows = dict(model_sources(_results()))
    assert set(rows) == {"deployed", "int8"}  # segformer describes nothing
    assert rows["deployed"] == (
        "robot.onnx (sha256 aaaaaaaaaaaa); gradients from the converted graph; scored with "
        "onnxruntime; parity vs onnxruntime: max |logit diff| 3.2e-06, argmax agreement 1.0000"
    )
    assert (
        "gradients from the dequantised INT8 stand-in of the file; scored with torch"
        in (rows["int8"])
    )
    assert "argmax agreement 0.9712" in rows["int8"]
    named = source_line(_info("/d/q.int8.onnx", INT8, quantized=True, gradient_source="/d/f.onnx"))
    assert "gradients from the float file f.onnx" in named


def test_html_and_markdown_render_the_sources(tmp_path: Path) -> None:
    results = _results()
    write_report(results, tmp_path)
    page = parse((tmp_path / "report.html").read_text(encoding="utf-8"))
    (table,) = [t for t in page.tables if t["caption"].startswith("Model sources")]
    cells = {row[0]["text"]: row[1]["text"] for row in table["rows"]}
    assert set(cells) == {"deployed", "int8"}
    assert "scored with onnxruntime" in cells["deployed"]
    text = matrix_markdown(results)
    assert "- `int8`: robot.int8.onnx (sha256 bbbbbbbbbbbb); gradients from the dequantised" in text


def test_no_sources_without_model_info(tmp_path: Path) -> None:
    results = make_results({("segformer", "none", "pgd", 0.0): 0.8}, defenses=(component("none"),))
    write_report(results, tmp_path)
    assert "Model sources" not in (tmp_path / "report.html").read_text(encoding="utf-8")
    assert "Model sources" not in matrix_markdown(results)
