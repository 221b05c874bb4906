"""Support-table schema: a typo anywhere in a table is a load error with the close match, never a weaker gate."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from importlib import resources
from pathlib import Path

import onnx
import pytest

from constraints import TargetError, lint
from constraints.cli import main

ROOT = Path(__file__).resolve().parents[2]


def _raw(name: str) -> dict:
    return json.loads(resources.files("constraints.tables").joinpath(f"{name}.json").read_text())


def _limit(data: dict, op: str, rule: str) -> dict:
    """The first limit of `op` with rule id `rule` ("LIM104/less_than": the one of that check kind)."""
    rule, _, check = rule.partition("/")
    return next(lim for lim in data["ops"][op]["limits"] if lim["rule"] == rule and check in ("", lim["check"]))


def _conv33(builder) -> onnx.ModelProto:
    b = builder()
    x = b.input("x", [1, 4, 40, 40])
    b.node("Conv", [x, b.weight("w", (4, 4, 33, 33))], "y", name="conv33", kernel_shape=[33, 33])
    return b.output("y").build()


def test_a_misspelt_fact_is_a_load_error_not_a_weaker_gate(tmp_path, builder):
    """The issue's case: "kernal" turned the 33x33 Conv's LIM102 error into a pass with a warning."""
    model = _conv33(builder)
    assert {f.rule for f in lint(model).errors} == {"LIM102"}  # the bundled table fails it
    data = _raw("orin-dla-trt10")
    _limit(data, "Conv", "LIM102")["fact"] = "kernal"
    table = tmp_path / "typo.json"
    table.write_text(json.dumps(data))
    with pytest.raises(TargetError) as info:
        lint(model, target=str(table))
    text = str(info.value)
    assert str(table) in text and "\n" not in text
    assert "ops.Conv.limits[1] (LIM102).fact: unknown fact 'kernal' (did you mean 'kernel'?)" in text
    onnx.save(model, tmp_path / "conv33.onnx")
    assert main([str(tmp_path / "conv33.onnx"), "--target", str(table)]) == 2  # a usage error, not a verdict


def _set(path: str, value):
    """A mutation that sets data[path] (dotted, [i] for list items, `op:RULE` for an op's limit)."""
    def apply(data: dict) -> None:
        keys = path.split(".")
        node = data
        for key in keys[:-1]:
            if ":" in key:
                op, rule = key.split(":")
                node = _limit(node, op, rule) if rule else node["ops"][op]
            else:
                node = node[key]
        node[keys[-1]] = value
    return apply


def _rename_op(old: str, new: str):
    def apply(data: dict) -> None:
        data["ops"][new] = data["ops"].pop(old)
    return apply


def _append_limit(op: str, limit: dict):
    def apply(data: dict) -> None:
        data["ops"][op].setdefault("limits", []).append({"sources": ["D1"], **limit})
    return apply


def _parser_op(name: str):
    def apply(data: dict) -> None:
        data["parser"]["ops"].append(name)
    return apply


TYPOS = [
    (_set("Conv:LIM103.maxx", 8), "(LIM103).maxx: unknown key for check 'range' (did you mean 'max'?)"),
    (_set("Conv:LIM102.max", "32"), "(LIM102).max: must be a number, not '32'"),
    (_set("Conv:LIM102.min", 40), "(LIM102): min 40 is above max 32"),
    (_set("Conv:LIM102.check", "rnage"), "(LIM102).check: unknown check 'rnage' (did you mean 'range'?)"),
    (_set("Conv:LIM102.severity", "warn"), "(LIM102).severity: 'warn' must be one of error, warning "
                                           "(did you mean 'warning'?)"),
    (_set("Conv:LIM102.scope", "parsr"), "(LIM102).scope: 'parsr' must be one of device, parser "
                                         "(did you mean 'parser'?)"),
    (_set("Conv:LIM102.rule", "LIM1022"), "unknown rule id 'LIM1022' (did you mean 'LIM102'?)"),
    (_set("Conv:LIM102.rule", "OPS001"), "OPS001 is not a LIM rule"),
    (_set("Conv:LIM102.sources", ["H@10.77"]), "(LIM102).sources: unknown citation tag 'H@10.77' "
                                               "(did you mean 'H@10.7'?)"),
    (_set("Conv:LIM104/less_than.other", "kernal"), "(LIM104).other: unknown fact 'kernal' (did you mean 'kernel'?)"),
    (_set("Conv:LIM101.value", "2"), "(LIM101).value: '2' is not a value of fact 'spatial_dims' (an integer)"),
    (_append_limit("Softmax", {"rule": "LIM102", "check": "range", "fact": "kernel", "max": 32}),
     "fact 'kernel' is not defined for Softmax (it has: axis, n_inputs, n_outputs)"),
    (_append_limit("Softmax", {"rule": "LIM113", "check": "cbuf", "banks": 16, "bytes": 2}),
     "'cbuf' reads spatial_dims, kernel, dilations, which Softmax does not define"),
    (_append_limit("Resize", {"rule": "LIM102", "check": "range", "fact": "mode", "max": 3}),
     "check 'range' cannot compare fact 'mode' (a str fact)"),
    (_append_limit("GRU", {"rule": "LIM114", "check": "equal", "fact": "n_inputs", "value": 3}),
     "never checked, a 'gpu' op runs only parser-scope limits"),
    (_set("default.limits", [{"rule": "LIM115", "check": "range", "fact": "n_inputs", "max": 2, "sources": ["D1"]}]),
     "default.limits: the default entry cannot carry limits"),
    (_rename_op("GRU", "GUR"), "ops.GUR: unknown ONNX op type 'GUR' (did you mean 'GRU'?)"),
    (_parser_op("Convv"), "parser.ops: unknown ONNX op type 'Convv' (did you mean 'Conv'?)"),
    (_set("limits.max_batch", {"vaule": 4096, "sources": ["D1"]}), "limits.max_batch.vaule: unknown key "
                                                                   "(did you mean 'value'?)"),
    (_set("limits.max_dim.value", "8192"), "limits.max_dim.value: must be a positive integer, not '8192'"),
    (_set("limits.dtypes.values", ["FLOAT", "FLAOT16"]), "unknown type 'FLAOT16' (did you mean 'FLOAT16'?)"),
    (_set("limits.max_batchh", {"value": 1, "sources": ["D1"]}), "limits.max_batchh: unknown limit "
                                                                "(did you mean 'max_batch'?)"),
    (_set("Conv:.statuss", "native"), "ops.Conv.statuss: unknown key (did you mean 'status'?)"),
    (_set("GRU:.family", "recurent"), "(did you mean 'recurrent'?)"),
]


@pytest.mark.parametrize(("mutate", "expected"), TYPOS, ids=[t[1][:48] for t in TYPOS])
def test_every_name_a_table_uses_is_checked_with_the_close_match(mutate, expected):
    data = _raw("orin-dla-trt10")
    mutate(data)
    with pytest.raises(TargetError) as info:
        from constraints.targets import parse_table

        parse_table(copy.deepcopy(data), path="typo.json")
    text = str(info.value)
    assert text.startswith("typo.json: invalid support table: ") and "\n" not in text
    assert expected in text, text


def test_node_facts_define_exactly_what_the_schema_lets_a_table_check(builder):
    """The loader's per-op fact names (facts_for) are the keys node_facts really returns."""
    from constraints.facts import FACT_NAMES, facts_for, node_facts
    from constraints.graph import GraphIndex

    b = builder()
    x = b.input("x", [1, 4, 8, 8])
    b.node("Conv", [x, b.weight("w", (4, 4, 3, 3))], "c", name="conv")
    b.node("MaxPool", ["c"], "p", name="pool", kernel_shape=[2, 2])
    b.node("Softmax", ["p"], "s", name="softmax", axis=1)
    b.node("Clip", ["s"], "k", name="clip")
    b.node("Add", ["k", "k"], "a", name="add")
    b.node("Reshape", ["a", b.init("shape", [1, 4, 4, 4], dtype="int64")], "r", name="reshape")
    b.node("Resize", ["r", "", b.init("scales", [1.0, 1.0, 2.0, 2.0])], "z", name="resize", mode="nearest")
    b.node("Relu", ["z"], "y", name="relu")
    model = b.output("y").build()
    index = GraphIndex.build(model, model)
    seen: set[str] = set()
    for i, node in enumerate(index.nodes):
        facts = set(node_facts(index, i))
        assert facts == facts_for(node.op_type), node.op_type
        seen |= facts
    assert seen <= FACT_NAMES and facts_for("Relu") == {"n_inputs", "n_outputs"}


def test_the_op_list_covers_every_onnx_op_and_dtypes_match_the_device_rules():
    """The canary of a new onnx release. `make test` runs it on the locked onnx, where it holds; `make
    test-latest` runs it on the newest release, which is where a release that adds ops is noticed."""
    from constraints.node_rules import DTYPE_NAMES
    from constraints.schema import ONNX_OP_TYPES
    from constraints.targets import DTYPES

    names = {s.name for s in onnx.defs.get_all_schemas_with_history() if s.domain in ("", "ai.onnx")}
    added = sorted(names - ONNX_OP_TYPES)
    assert added == [], (f"onnx {onnx.__version__} added ops {', '.join(added)}: list them in constraints/schema.py, "
                         "classify them in the tables, then refresh the lock (make lock)")
    assert set(DTYPE_NAMES.values()) == set(DTYPES)


@pytest.mark.parametrize("flags", [["-O"], []])
def test_a_check_kind_without_an_evaluator_fails_at_import_even_under_python_O(flags):
    """The schema/evaluator agreement was an `assert`, which `python -O` drops."""
    script = ("import importlib\nimport constraints.checks as c, constraints.targets as t\n"
              "t.CHECKS['bogus'] = t.CHECKS['range']\n"
              "importlib.reload(c)\n")
    done = subprocess.run([sys.executable, *flags, "-c", script], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)
    assert done.returncode != 0 and "check kinds without an evaluator: bogus" in done.stderr, done.stderr
    clean = subprocess.run([sys.executable, *flags, "-c", "import constraints.checks"], capture_output=True,
                           text=True, timeout=120, cwd=ROOT)
    assert clean.returncode == 0, clean.stderr


def test_the_linter_cites_its_sources_not_paths_outside_the_repo():
    """Docs, comments and table notes name the NVIDIA documents, not a file that is not in the repo."""
    files = [*sorted((ROOT / "constraints").rglob("*.py")), *sorted((ROOT / "constraints" / "tables").glob("*.json")),
             ROOT / "docs" / "lint.md", *sorted((ROOT / "tests" / "constraints").glob("*.py"))]
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    section = readme[readme.index("## Lint a model for the DLA"):]
    section = section[:section.index("\n## ", 4)]
    texts = {str(p.relative_to(ROOT)): p.read_text(encoding="utf-8") for p in files} | {"README tp-lint": section}
    needles = ("shared/" + "reference", "dla_" + "support.md")  # split so that this file does not match itself
    assert [name for name, text in texts.items() if any(n in text for n in needles)] == []
    for name in ("orin-dla-trt10", "orin-dla-trt8.6"):
        notes = " ".join(_raw(name)["notes"])
        assert "NVIDIA" in notes and "DLA Supported Layers and Restrictions" in notes
