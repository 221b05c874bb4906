"""`lint()`: load -> validate -> graph facts -> node and graph rules -> partition -> Report."""

from __future__ import annotations

import os
from collections import Counter
from typing import TYPE_CHECKING, Any

from constraints.catalog import parse_rule_patterns, rule_matches
from constraints.graph import GraphIndex
from constraints.graph_rules import (
    attention_findings,
    boundary_shape_findings,
    fused_attention,
    sparse_findings,
    structure_findings,
)
from constraints.loader import load_model, validate
from constraints.node_rules import evaluate_nodes, module_path
from constraints.partition import estimate_partition
from constraints.report import SEVERITIES, Finding, Report
from constraints.targets import DEFAULT_TARGET, Target, load_target

if TYPE_CHECKING:
    from onnx import ModelProto

_SEVERITY_ORDER = {s: k for k, s in enumerate(SEVERITIES)}


def lint(
    model: str | os.PathLike[str] | ModelProto,
    target: str | os.PathLike[str] | Target = DEFAULT_TARGET,
    allow_gpu_fallback: bool = False,
    select: str | list[str] | tuple[str, ...] | None = None,
    ignore: str | list[str] | tuple[str, ...] | None = None,
    strict: bool = False,
) -> Report:
    """Lint an ONNX model (path or ModelProto) against a target's support table.

    Raises ModelInputError for unusable input and TargetError for an unknown target; every
    problem of a usable model is a Finding of the returned Report. `select`/`ignore` take
    rule ids or prefixes ("LIM", "OPS001"); `strict` makes warnings fail the verdict.
    """
    table = load_target(target)
    try:
        selected, ignored = parse_rule_patterns(select), parse_rule_patterns(ignore)
    except ValueError as exc:
        from constraints.errors import TargetError

        raise TargetError(str(exc)) from None
    loaded = load_model(model)
    fallback = allow_gpu_fallback and table.is_dla
    inferred, validity = validate(loaded)
    index = GraphIndex.build(loaded.model, inferred)
    findings: list[Finding] = list(loaded.findings) + validity
    findings += structure_findings(index, table)
    findings += boundary_shape_findings(index, table)
    verdicts = evaluate_nodes(index, table, fallback)
    findings += verdicts.findings
    if table.is_dla:
        cited = tuple(s for s in ("CL", "I-2318") if s in table.sources)
        for i in fused_attention(index):
            node = index.nodes[i]
            findings.append(Finding(
                "POL001", "warning" if fallback else "error",
                f"fused attention op {node.op_type}: no attention on the DLA part (mission policy)",
                node=index.names[i], op_type=node.op_type, node_index=i, module=module_path(node),
                hint="keep attention outside the DLA graph", sources=cited))
    findings += attention_findings(index, table, fallback)
    findings += sparse_findings(index, loaded.model, table, fallback)
    summary = _summary(loaded, index, table, verdicts.placement, validity, fallback)
    if fallback:
        part = estimate_partition(index, verdicts.placement)
        summary["partition"] = part.to_dict(index)
        limit = table.limit_value("max_loadables")
        if limit and len(part.subgraphs) > limit:
            findings.append(Finding(
                "PRT001", "error", f"{len(part.subgraphs)} DLA subgraphs (loadables) exceed the limit of {limit} "
                "per DLA core", limit=f"DLA subgraphs <= {limit}", actual=str(len(part.subgraphs)),
                hint="move the GPU-only ops to the start or end of the network so the DLA part is contiguous",
                sources=table.limit_sources("max_loadables")))
        findings.append(Finding(
            "PRT002", "info", f"estimated partition: {len(part.subgraphs)} DLA subgraph(s), {part.transitions} "
            f"DLA<->GPU transition(s), {part.dla_nodes}/{part.dla_nodes + part.gpu_nodes} compute nodes on DLA "
            f"({100 * part.dla_share:.1f}%)", actual=str(part.transitions),
            hint="every transition adds a reformat copy; fewer subgraphs is faster",
            sources=tuple(s for s in ("D1", "FAQ", "TUT") if s in table.sources)))
    if selected:
        findings = [f for f in findings if rule_matches(f.rule, selected)]
    if ignored:
        findings = [f for f in findings if not rule_matches(f.rule, ignored)]
    findings.sort(key=lambda f: (_SEVERITY_ORDER[f.severity], f.node_index if f.node_index is not None else -1, f.rule))
    report = Report(model=loaded.name, target=table.name, findings=tuple(findings), summary=summary,
                    strict=strict, table_version=table.table_version)
    report.summary.update(report.counts())
    report.summary["verdict"] = report.verdict
    return report


def _summary(loaded: Any, index: GraphIndex, table: Target, placement: list[str], validity: list[Finding],
             fallback: bool) -> dict[str, Any]:
    places = Counter(placement)
    compute = places.get("dla", 0) + places.get("gpu", 0)
    model = loaded.model
    ops = Counter((("" if n.domain in ("", "ai.onnx") else n.domain + ".") + n.op_type) for n in index.nodes)
    return {
        "nodes": len(index.nodes),
        "opset": index.opset,
        "ir_version": int(model.ir_version),
        "producer": f"{model.producer_name} {model.producer_version}".strip(),
        "target_title": table.title,
        "device": table.device,
        "allow_gpu_fallback": fallback,
        "checker": "failed" if any(f.rule == "MOD001" for f in validity) else "ok",
        "shape_inference": "failed" if any(f.rule == "MOD002" for f in validity) else "ok",
        "placement": {k: places.get(k, 0) for k in ("dla", "gpu", "folded", "passthrough")},
        "dla_share": round(places.get("dla", 0) / compute, 4) if table.is_dla and compute else 0.0,
        "external_data_bytes": loaded.external_bytes,
        "op_types": dict(sorted(ops.items())),
    }
