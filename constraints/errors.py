"""Exceptions of the linter: unusable input, bad tables, and a failed ship gate."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from constraints.report import Report


class ConstraintsError(Exception):
    """Base class of every error this package raises on purpose."""


class ModelInputError(ConstraintsError, ValueError):
    """The model cannot be linted at all: missing, empty, not ONNX, too large, ... (CLI exit 2)."""


class TargetError(ConstraintsError, ValueError):
    """An unknown target, a support table that does not validate, or an option the target cannot take
    (a rule pattern, `min_dla_fraction`) (CLI exit 2)."""


class LintError(ConstraintsError):
    """A model that fails the gate. `.report` holds the full report with every finding."""

    def __init__(self, report: Report) -> None:
        self.report = report
        counts = report.counts()
        first = next((f for f in report.findings if f.severity == "error"), None)
        where = f"; first: {first.rule} {first.node or '<graph>'} ({first.op_type}): {first.message}" if first else ""
        super().__init__(
            f"{report.model}: fails target {report.target} with {counts['error']} error(s) "
            f"and {counts['warning']} warning(s){where}"
        )
