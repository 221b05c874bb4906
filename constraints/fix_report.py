"""The result of `constraints.fix` (`tp-lint --fix`) and its text and JSON forms: data and rendering only.

`FixResult` holds the rewrites by node, the refusals with their reasons, the cleanup counts, the
parity run, the lint reports before and after, the written path (None when nothing was written) and,
when nothing was written because a check failed, `failure`. Exit codes (`exit_code`): 0 the fixed graph
was written and passes the lint, 1 it was written and still fails, or nothing was written because
the fixed graph failed a check (parity, onnx.checker, shape inference).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

from constraints.edit import Cleanup
from constraints.formats import finding_row, one_line
from constraints.parity import Parity

if TYPE_CHECKING:
    from onnx import ModelProto

    from constraints.report import Report


@dataclass(frozen=True)
class NodeRewrite:
    """One node rewritten: its name in the input model, op type, the unit and what it became."""

    node: str
    op_type: str
    rewrite: str
    became: str
    nodes: tuple[str, ...] = ()  # the names of the new nodes (none when the node was removed)

    def to_dict(self) -> dict[str, Any]:
        return {"node": self.node, "op_type": self.op_type, "rewrite": self.rewrite, "became": self.became,
                "nodes": list(self.nodes)}


@dataclass(frozen=True)
class NodeRefusal:
    """One node left as is, and why."""

    node: str
    op_type: str
    rewrite: str
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return {"node": self.node, "op_type": self.op_type, "rewrite": self.rewrite, "reason": self.reason}


@dataclass(frozen=True)
class FixResult:
    """What `fix` did. `after` is the lint of the fixed graph (None when a check failed); `output` the
    path written (None when nothing was written); `fixed` the fixed model when every check passed."""

    model: str
    target: str
    rewrites: tuple[NodeRewrite, ...]
    refusals: tuple[NodeRefusal, ...]
    cleanup: Cleanup
    parity: Parity | None
    before: Report
    after: Report | None
    output: str | None = None
    failure: str = ""
    fixed: ModelProto | None = field(default=None, repr=False, compare=False)

    @property
    def written(self) -> bool:
        return self.output is not None

    @property
    def verdict_before(self) -> Literal["pass", "fail"]:
        return self.before.verdict

    @property
    def verdict_after(self) -> Literal["pass", "fail"] | None:
        return self.after.verdict if self.after is not None else None

    @property
    def dla_share_before(self) -> float:
        return self.before.summary.dla_share

    @property
    def dla_share_after(self) -> float | None:
        return self.after.summary.dla_share if self.after is not None else None

    def exit_code(self) -> int:
        """0 when the fixed graph passes the lint (and was written, when a path was given); 1 otherwise."""
        return 0 if not self.failure and self.after is not None and self.after.passed else 1

    def to_dict(self) -> dict[str, Any]:
        """The JSON form: the lists, the parity, both verdicts and DLA shares, both lint summaries."""
        return {
            "model": self.model, "target": self.target, "output": self.output, "written": self.written,
            "failure": self.failure or None,
            "rewrites": [r.to_dict() for r in self.rewrites], "refusals": [r.to_dict() for r in self.refusals],
            "cleanup": dataclasses.asdict(self.cleanup),
            "parity": self.parity.to_dict() if self.parity is not None else None,
            "before": _side(self.before), "after": _side(self.after) if self.after is not None else None,
        }


def _side(report: Report) -> dict[str, Any]:
    return {"verdict": report.verdict, "dla_share": report.summary.dla_share,
            "findings": [f.to_dict() for f in report.findings], "summary": report.summary.to_dict()}


def parity_line(parity: Parity) -> str:
    """'parity: ...' saying whether every output matched, and the worst one."""
    worst = parity.worst
    if worst is None:
        return "parity: the graph has no outputs"
    count = len(parity.outputs)
    head = (f"parity: {count} output(s) match on onnxruntime (seed {parity.seed})" if parity.ok
            else f"parity: FAILED on onnxruntime (seed {parity.seed})")
    text = worst.describe(parity.tolerance)
    return f"{head}: worst {text}" if not worst.reason else f"{head}: {text}"


def side_line(label: str, report: Report) -> str:
    """'before: FAIL, 2 error(s), 0 warning(s); 93.1% of compute nodes on DLA (27 of 29)'."""
    s, counts = report.summary, report.counts()
    text = f"{label}: {report.verdict.upper()}, {counts['error']} error(s), {counts['warning']} warning(s)"
    if s.device == "dla":
        text += f"; {100 * s.dla_share:.1f}% of compute nodes on DLA ({s.placement.dla} of {s.compute_nodes})"
    return text


def fix_to_text(result: FixResult) -> str:
    """The rewrites and refusals by node, the cleanup, the parity, the findings left, before and after."""
    where = result.output or "(not written)"
    rows = [f"tp-lint --fix: {result.model} -> {where} on {result.target}"]
    rows += [f"rewrote {r.node} [{r.op_type}]: {r.became}" for r in result.rewrites]
    rows += [f"left as is: {r.node} [{r.op_type}]: {r.reason}" for r in result.refusals]
    c = result.cleanup
    rows.append(f"cleanup: {c.merged_reshapes} Reshape pair(s) merged, {c.removed_reshapes} Reshape(s) to their own "
                f"shape removed, {c.dead_nodes} dead node(s), {c.dead_initializers} unused initializer(s) removed")
    if result.parity is not None:
        rows.append(parity_line(result.parity))
    if result.after is not None:
        rows += [finding_row(f) for f in result.after.findings]
    rows.append(side_line("before", result.before))
    if result.after is not None:
        rows.append(side_line("after ", result.after))
    rows.append(f"wrote {result.output}" if result.written
                else f"nothing written: {result.failure or 'no output path given'}")
    return "\n".join(one_line(r) for r in rows) + "\n"


def render_fix(result: FixResult, fmt: str = "text") -> str:
    """`fix_to_text`, or the JSON of `FixResult.to_dict` ("json")."""
    if fmt == "json":
        return json.dumps(result.to_dict(), indent=2) + "\n"
    if fmt == "text":
        return fix_to_text(result)
    raise ValueError(f"--fix prints text or json, not {fmt!r}")
