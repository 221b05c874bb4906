"""Report formats: a JSON-ready dict / JSON text, and plain text (one row per finding + summary)."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from constraints.report import Finding, Report

_LABELS = {"error": "ERROR", "warning": "WARNING", "info": "INFO"}


def report_to_dict(report: Report) -> dict[str, Any]:
    """{"model", "target", "verdict", "findings": [...], "summary": {...}} (+ table_version, strict)."""
    return {
        "model": report.model,
        "target": report.target,
        "table_version": report.table_version,
        "verdict": report.verdict,
        "strict": report.strict,
        "findings": [f.to_dict() for f in report.findings],
        "summary": dict(report.summary),
    }


def report_to_json(report: Report, indent: int | None = 2) -> str:
    return json.dumps(report_to_dict(report), indent=indent, sort_keys=False)


def finding_row(finding: Finding) -> str:
    """One line: severity, rule, node [op] (module), message, limit/actual, hint, sources."""
    where = finding.node or "<graph>"
    if finding.op_type:
        where += f" [{finding.op_type}]"
    if finding.module:
        where += f" @ {finding.module}"
    parts = [f"{_LABELS[finding.severity]:<7} {finding.rule}  {where}: {finding.message}"]
    if finding.hint:
        parts.append(f"hint: {finding.hint}")
    if finding.sources:
        parts.append(f"[{', '.join(finding.sources)}]")
    return " | ".join(parts)


def summary_line(report: Report) -> str:
    s = report.summary
    counts = report.counts()
    place = s.get("placement", {})
    text = (f"{report.verdict.upper()}: {report.model} on {report.target}: {counts['error']} error(s), "
            f"{counts['warning']} warning(s), {counts['info']} info; {s.get('nodes', 0)} nodes "
            f"({place.get('dla', 0)} DLA, {place.get('gpu', 0)} GPU, {place.get('folded', 0)} folded)")
    if s.get("device") == "dla":
        text += f", {100 * s.get('dla_share', 0.0):.1f}% of compute nodes on DLA"
    part = s.get("partition")
    if part:
        text += f"; partition: {part['dla_subgraphs']} DLA subgraph(s), {part['transitions']} transition(s)"
    if report.strict:
        text += " [strict]"
    return text


def report_to_text(report: Report) -> str:
    rows = [finding_row(f) for f in report.findings]
    rows.append(summary_line(report))
    return "\n".join(rows) + "\n"
