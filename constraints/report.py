"""Findings and the lint report (the result of `constraints.lint`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from constraints.errors import LintError

Severity = Literal["error", "warning", "info"]
SEVERITIES: tuple[Severity, ...] = ("error", "warning", "info")


@dataclass(frozen=True)
class Finding:
    """One problem: which rule, how bad, where (node name and op type), what limit, how to fix it.

    `limit` is the violated limit as text ("kernel in [1, 32]") and `actual` the value found
    ("33x33"); `sources` are the citation tags of the support table (e.g. "D1", "H@10.7").
    `module` is the PyTorch module path when the exporter recorded one (dynamo `namespace`).
    """

    rule: str
    severity: Severity
    message: str
    node: str = ""
    op_type: str = ""
    hint: str = ""
    limit: str = ""
    actual: str = ""
    sources: tuple[str, ...] = ()
    node_index: int | None = None
    module: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; the keys of the issue's schema first, extras after."""
        return {
            "rule": self.rule,
            "severity": self.severity,
            "node": self.node,
            "op_type": self.op_type,
            "message": self.message,
            "hint": self.hint,
            "limit": self.limit,
            "actual": self.actual,
            "sources": list(self.sources),
            "node_index": self.node_index,
            "module": self.module,
        }


@dataclass(frozen=True)
class Report:
    """All findings for one model and one target, the verdict and a summary.

    `verdict` is "fail" when there is an error finding, or a warning under `strict`.
    """

    model: str
    target: str
    findings: tuple[Finding, ...]
    summary: dict[str, Any] = field(default_factory=dict)
    strict: bool = False
    table_version: str = ""

    def counts(self) -> dict[str, int]:
        """Number of findings per severity."""
        out = {s: 0 for s in SEVERITIES}
        for finding in self.findings:
            out[finding.severity] += 1
        return out

    @property
    def errors(self) -> tuple[Finding, ...]:
        return tuple(f for f in self.findings if f.severity == "error")

    @property
    def warnings(self) -> tuple[Finding, ...]:
        return tuple(f for f in self.findings if f.severity == "warning")

    @property
    def verdict(self) -> Literal["pass", "fail"]:
        counts = self.counts()
        failing = counts["error"] > 0 or (self.strict and counts["warning"] > 0)
        return "fail" if failing else "pass"

    @property
    def passed(self) -> bool:
        return self.verdict == "pass"

    def exit_code(self) -> int:
        """CLI exit code for this report: 0 pass, 1 fail."""
        return 0 if self.passed else 1

    def raise_for_verdict(self, strict: bool | None = None) -> Report:
        """Raise `LintError` (carrying this report) when the model fails; return self otherwise.

        `strict` overrides the report's own setting (warnings then fail too).
        """
        use_strict = self.strict if strict is None else strict
        counts = self.counts()
        if counts["error"] or (use_strict and counts["warning"]):
            raise LintError(self)
        return self

    def by_rule(self, rule: str) -> tuple[Finding, ...]:
        """Findings whose rule id starts with `rule`."""
        return tuple(f for f in self.findings if f.rule.startswith(rule))

    def to_dict(self) -> dict[str, Any]:
        from constraints.formats import report_to_dict

        return report_to_dict(self)

    def to_json(self, indent: int | None = 2) -> str:
        from constraints.formats import report_to_json

        return report_to_json(self, indent=indent)

    def to_text(self) -> str:
        from constraints.formats import report_to_text

        return report_to_text(self)

    def to_sarif(self, indent: int | None = 2) -> str:
        from constraints.sarif import report_to_sarif_json

        return report_to_sarif_json(self, indent=indent)
