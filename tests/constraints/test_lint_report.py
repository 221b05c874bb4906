"""The lint report is data with a typed summary; the formats and the export gate read it, one way."""

from __future__ import annotations

import ast
import dataclasses
import json
from pathlib import Path

import pydantic
import pytest

from constraints import lint
from constraints.report import Report

ROOT = Path(__file__).resolve().parents[2]
# the keys of the summary that the JSON report and the export manifest (lint.summary) have always had
MANIFEST_KEYS = {"nodes", "opset", "ir_version", "producer", "target_title", "device", "allow_gpu_fallback",
                 "checker", "shape_inference", "placement", "dla_share", "external_data_bytes", "op_types",
                 "error", "warning", "info", "verdict"}


def _imports(path: Path) -> set[str]:
    """Every module a file imports, at module level or inside functions."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_the_report_module_imports_no_output_format():
    imported = _imports(ROOT / "constraints" / "report.py")
    assert not imported & {"constraints.formats", "constraints.sarif"}, imported
    assert not {name for name in dir(Report) if name.startswith("to_")}  # rendering lives in the formats


def test_the_summary_is_a_closed_typed_model(builder, dense_graph):
    from constraints.report import LintSummary, Placement

    report = lint(dense_graph(builder()).build(), allow_gpu_fallback=True)
    summary = report.summary
    assert isinstance(summary, LintSummary) and isinstance(summary.placement, Placement)
    assert summary.placement.dla == summary.partition.dla_nodes and summary.verdict == report.verdict
    assert (summary.error, summary.warning, summary.info) == tuple(report.counts().values())
    with pytest.raises(pydantic.ValidationError):
        summary.nodes = 0  # frozen
    fields = summary.model_dump()
    with pytest.raises(pydantic.ValidationError, match="extra"):
        LintSummary(**fields, dla_fraction=1.0)  # a misspelt or unknown key is refused
    with pytest.raises(pydantic.ValidationError):
        LintSummary(**{**fields, "nodes": "14"})  # strict types
    assert LintSummary.model_validate_json(json.dumps(summary.to_dict())) == summary  # the JSON form round-trips


def test_formats_and_the_manifest_write_the_typed_summary_with_the_old_keys(builder, dense_graph):
    from constraints.formats import render, report_to_dict
    from constraints.report import LintSummary

    report = lint(dense_graph(builder()).build())
    as_json = json.loads(render(report, "json"))["summary"]
    assert as_json == report.summary.to_dict() == report_to_dict(report)["summary"]
    assert set(as_json) == set(LintSummary.model_fields) and set(as_json) >= MANIFEST_KEYS
    assert as_json["partition"] is None and as_json["placement"]["dla"] == report.summary.placement.dla
    sarif = json.loads(render(report, "sarif"))["runs"][0]["properties"]["summary"]
    assert sarif == as_json
    from tp_plugin.export.gate import lint_summary

    record = lint_summary(report)
    assert record["summary"] == as_json and json.loads(json.dumps(record))["summary"] == as_json


def test_a_report_whose_summary_disagrees_with_its_findings_is_refused(builder):
    b = builder()
    b.node("Identity", [b.input("x", [1, 4, 8, 8])], "y", name="ident")
    report = lint(b.output("y").build())
    assert report.verdict == "pass" and report.summary.warning == 1
    with pytest.raises(ValueError, match="the findings give"):
        dataclasses.replace(report, strict=True)  # the warning now fails, but the summary says pass
    with pytest.raises(ValueError, match="the findings give"):
        dataclasses.replace(report, findings=())
    assert dataclasses.replace(report, model="renamed.onnx").summary == report.summary
