"""SARIF 2.1.0 output for code-scanning UIs: one run, the rule catalog, one result per finding."""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
from typing import TYPE_CHECKING, Any

from constraints.catalog import RULES
from constraints.formats import fallback_warning

if TYPE_CHECKING:
    from constraints.report import Report

SARIF_SCHEMA = "https://json.schemastore.org/sarif-2.1.0.json"
_LEVELS = {"error": "error", "warning": "warning", "info": "note"}
_DEFAULT_LEVEL = {"MOD": "error", "OPS": "error", "LIM": "error", "SHP": "error", "POL": "error", "PRT": "note",
                  "QNT": "error"}


def _artifact(model: str) -> dict[str, Any]:
    path = pathlib.PurePath(model)
    if os.path.isabs(model):
        return {"uri": pathlib.Path(model).as_uri()}
    if model.startswith("<"):
        return {"uri": "memory/" + model.strip("<>").replace(" ", "_")}
    return {"uri": path.as_posix(), "uriBaseId": "SRCROOT"}


def report_to_sarif(report: Report) -> dict[str, Any]:
    from constraints import __version__

    rule_ids = list(RULES)
    rules = [
        {
            "id": rule.id,
            "name": rule.name,
            "shortDescription": {"text": rule.summary},
            "defaultConfiguration": {"level": _DEFAULT_LEVEL[rule.id[:3]]},
        }
        for rule in RULES.values()
    ]
    artifact = _artifact(report.model)
    results = []
    for finding in report.findings:
        text = finding.message + (f" Hint: {finding.hint}" if finding.hint else "")
        location: dict[str, Any] = {"physicalLocation": {"artifactLocation": dict(artifact)}}
        if finding.node:
            location["logicalLocations"] = [{
                "name": finding.node,
                "fullyQualifiedName": f"graph/{finding.node}",
                "kind": "function",
            }]
        digest = hashlib.sha256(f"{finding.rule}|{finding.node}|{finding.message}".encode()).hexdigest()[:32]
        result: dict[str, Any] = {
            "ruleId": finding.rule,
            "ruleIndex": rule_ids.index(finding.rule),
            "level": _LEVELS[finding.severity],
            "message": {"text": text},
            "locations": [location],
            "partialFingerprints": {"tpLintFinding/v1": digest},
            "properties": {
                "op_type": finding.op_type, "limit": finding.limit, "actual": finding.actual,
                "sources": list(finding.sources), "module": finding.module, "node_index": finding.node_index,
            },
        }
        results.append(result)
    invocation: dict[str, Any] = {"executionSuccessful": True}
    warning = fallback_warning(report)
    if warning:  # GPU fallback put compute nodes on the GPU: say so where a SARIF viewer shows run notes
        invocation["toolExecutionNotifications"] = [{"level": "warning", "message": {"text": warning}}]
    run: dict[str, Any] = {
        "tool": {"driver": {"name": "tp-lint", "version": __version__, "rules": rules}},
        "artifacts": [{"location": dict(artifact)}],
        "results": results,
        "invocations": [invocation],
        "properties": {"target": report.target, "table_version": report.table_version,
                       "verdict": report.verdict, "relies_on_gpu_fallback": report.summary.relies_on_gpu_fallback,
                       "summary": report.summary.to_dict()},
    }
    if artifact.get("uriBaseId"):
        run["originalUriBaseIds"] = {"SRCROOT": {"uri": pathlib.Path.cwd().as_uri() + "/"}}
    return {"$schema": SARIF_SCHEMA, "version": "2.1.0", "runs": [run]}


def report_to_sarif_json(report: Report, indent: int | None = 2) -> str:
    return json.dumps(report_to_sarif(report), indent=indent)
