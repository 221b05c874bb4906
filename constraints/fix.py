"""`fix()` (`tp-lint MODEL --fix -o FIXED.onnx`): rewrite what the linter's hints name into DLA-native ops,
prove on onnxruntime that nothing changed, write the fixed graph atomically, lint it again.

Steps: lint the model as it is (`before`); load it (external weights read, from the model's folder
only), set `input_shapes`, infer and fold as the linter does to learn static shapes and constants;
apply the rewrite unit of every node's op type (constraints/rewrites.py: a Replacement is spliced in
at the node's place, an Alias rewires its readers, a Refusal is recorded with its reason); clean up
(Reshape pairs merged, dead nodes and initializers removed); check the fixed graph with onnx.checker
(full check) and strict shape inference and that its inputs and outputs are those of the model; run
both on onnxruntime with seeded inputs (constraints/parity.py) and write nothing unless every output
matches; write `output` (temp file + rename in its folder); lint the written graph (`after`).

Graph input and output names, element types and shapes never change; with `input_shapes` the inputs
carry the static dims given (the engine TensorRT builds is static anyway). A model that cannot be
fixed at all (unreadable, unsafe or missing external data, failing onnx.checker, a dynamic input
without `input_shapes`, over 2 GiB, onnxruntime cannot run it) raises ModelInputError; an `output`
that is the input file, a folder, or in a missing folder raises FixError. A fixed graph that fails
a check is not written: `FixResult.failure` says why.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

from constraints.edit import GraphEdit
from constraints.errors import ConstraintsError, ModelInputError
from constraints.fix_report import FixResult, NodeRefusal, NodeRewrite
from constraints.graph import DEFAULT_DOMAINS
from constraints.parity import TOLERANCE, Parity, compare, input_arrays
from constraints.rewrites import REWRITES, Alias, Refusal, Replacement
from constraints.targets import DEFAULT_TARGET, Target

if TYPE_CHECKING:
    from onnx import ModelProto

    from constraints.loader import LoadedModel
    from constraints.report import Report

__all__ = ["FixError", "FixResult", "fix"]


class FixError(ConstraintsError, ValueError):
    """An output that --fix refuses to write: the input file itself, a folder, a missing folder (CLI exit 2)."""


def fix(
    model: str | os.PathLike[str] | ModelProto,
    output: str | os.PathLike[str] | None = None,
    target: str | os.PathLike[str] | Target = DEFAULT_TARGET,
    input_shapes: Mapping[str, Sequence[int]] | None = None,
    allow_gpu_fallback: bool = False,
    select: str | list[str] | tuple[str, ...] | None = None,
    ignore: str | list[str] | tuple[str, ...] | None = None,
    strict: bool = False,
    min_dla_fraction: float | None = None,
    fold: bool = True,
    seed: int = 0,
    tolerance: float = TOLERANCE,
) -> FixResult:
    """Rewrite `model` (a path or a ModelProto, never mutated) into DLA-native ops; write it to `output`.

    The lint options (`target` ... `fold`) are those of `constraints.lint`, used for the lint before
    and after. `seed` draws the parity inputs; an output matches when its max abs error is at most
    `tolerance` times max(1e-12, max |original output|), or within the original graph's own float32
    noise (constraints/parity.py has the rule). Without `output` nothing is written and
    `FixResult.fixed` holds the fixed model (when every check passed).
    """
    from constraints.lint import lint

    def judged(subject: str | os.PathLike[str] | ModelProto) -> Report:
        return lint(subject, target=target, allow_gpu_fallback=allow_gpu_fallback, select=select, ignore=ignore,
                    strict=strict, min_dla_fraction=min_dla_fraction, input_shapes=input_shapes, fold=fold)

    target_path = _checked_output(model, output)
    before = judged(model)
    loaded, inferred = _prepared(model, input_shapes)
    if target_path is not None and loaded.folder is not None and any(
            _same_file(os.path.join(loaded.folder, ref.location), target_path) for ref in loaded.external):
        raise FixError(f"-o {target_path} holds the input model's external weights; name another file")
    original = _copy(loaded.model)
    edit = _analysed(loaded, inferred)
    rewrites, refusals = _apply(edit)
    cleanup = edit.cleanup()
    fixed = edit.model
    failure = _check(original, fixed)
    parity: Parity | None = None
    if not failure:
        try:
            parity = compare(original, fixed, seed=seed, tolerance=tolerance)
        except ModelInputError:
            raise
        except Exception as exc:
            failure = f"onnxruntime cannot run the fixed graph: {type(exc).__name__}: {_one_line(exc)}"
    if parity is not None and not parity.ok:
        failure = parity.failure()
    result = FixResult(model=before.model, target=before.target, rewrites=tuple(rewrites), refusals=tuple(refusals),
                       cleanup=cleanup, parity=parity, before=before, after=None,
                       failure=failure)
    if failure:
        return result
    if target_path is not None:
        from constraints.atomic import write_atomic

        try:
            write_atomic(target_path, fixed.SerializeToString())
        except OSError as exc:
            raise FixError(f"cannot write {target_path}: {exc.strerror or exc}") from None
    after = judged(target_path if target_path is not None else fixed)
    return dataclasses.replace(result, after=after, output=target_path, fixed=fixed)


def _checked_output(model: object, output: str | os.PathLike[str] | None) -> str | None:
    """`output` as a path --fix may write, or FixError naming why not."""
    if output is None:
        return None
    path = os.fspath(output)
    if os.path.isdir(path):
        raise FixError(f"-o {path} is a directory; name the fixed .onnx file")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FixError(f"-o: folder {folder} does not exist")
    if isinstance(model, (str, os.PathLike)) and _same_file(os.fspath(model), path):
        raise FixError(f"-o {path} is the input model; --fix never overwrites it, name another file")
    return path


def _same_file(a: str, b: str) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist
        return False


def _prepared(model: str | os.PathLike[str] | ModelProto, input_shapes: Mapping[str, Sequence[int]] | None
              ) -> tuple[LoadedModel, ModelProto | None]:
    """The model as an owned copy with its external weights read and the input shapes set, and its
    shape-inferred copy; ModelInputError when it cannot be fixed."""
    from onnx import external_data_helper

    from constraints.loader import PROTOBUF_LIMIT, load_model, set_input_shapes, validate

    loaded = load_model(model)
    unsafe = [f for f in loaded.findings if f.rule in ("MOD007", "MOD008", "MOD011")]
    if unsafe:
        raise ModelInputError(f"{loaded.name}: {unsafe[0].message}; --fix needs every weight")
    if loaded.external_bytes + loaded.model.ByteSize() > PROTOBUF_LIMIT:
        raise ModelInputError(f"{loaded.name}: over 2 GiB with its weights; --fix writes one .onnx file, which "
                              "cannot hold that")
    if not loaded.owned:
        loaded.model, loaded.owned = _copy(loaded.model), True
    if loaded.external and loaded.folder is not None:
        external_data_helper.load_external_data_for_model(loaded.model, loaded.folder)
    if input_shapes is not None:
        set_input_shapes(loaded, input_shapes)
    inferred, validity = validate(loaded)
    if validity:
        raise ModelInputError(f"{loaded.name}: {validity[0].message}; --fix needs a model that onnx checks")
    input_arrays(loaded.model)  # static inputs, or ModelInputError naming the --input-shape to give
    return loaded, inferred


def _analysed(loaded: LoadedModel, inferred: ModelProto | None) -> GraphEdit:
    """The GraphEdit of the model: types as the linter sees them (inferred, then refined by folding)."""
    from constraints.fold import fold_constants
    from constraints.graph import GraphIndex

    index = GraphIndex.build(loaded.model, inferred)
    folded = fold_constants(index, loaded.model)
    types = dict(index.info)
    types.update(folded.index.info)
    return GraphEdit(loaded.model, types, index.constant)


def _apply(edit: GraphEdit) -> tuple[list[NodeRewrite], list[NodeRefusal]]:
    """Every node's rewrite unit, in graph order; the records by the node's name as exported."""
    rewrites: list[NodeRewrite] = []
    refusals: list[NodeRefusal] = []
    for k, node in enumerate(list(edit.model.graph.node)):
        unit = REWRITES.get(node.op_type) if node.domain in DEFAULT_DOMAINS else None
        if unit is None or (not unit.constants and all(t in edit.constant for t in node.input if t)):
            continue  # a build-time constant (shape arithmetic) is folded by TensorRT, not a layer
        name = node.name or f"<{node.op_type}#{k}>"
        try:
            outcome = unit.apply(edit, node)
        except Exception as exc:  # a bug in one unit leaves that node as it is; the others go on
            outcome = Refusal(f"the {unit.name} rewrite failed: {type(exc).__name__}: {_one_line(exc)}")
        if isinstance(outcome, Alias):
            why = edit.alias(node, outcome.source)
            outcome = Refusal(why) if why else outcome
        if isinstance(outcome, Replacement):
            edit.replace(node, outcome.nodes)
            rewrites.append(NodeRewrite(name, node.op_type, unit.name, outcome.became, tuple(n.name for n in
                                                                                          outcome.nodes)))
        elif isinstance(outcome, Alias):
            rewrites.append(NodeRewrite(name, node.op_type, unit.name, outcome.became))
        elif isinstance(outcome, Refusal):
            refusals.append(NodeRefusal(name, node.op_type, unit.name, outcome.reason))
    return rewrites, refusals


def _check(original: ModelProto, fixed: ModelProto) -> str:
    """'' when the fixed graph passes onnx.checker (full) and strict shape inference and keeps the model's
    inputs and outputs; else what failed."""
    import onnx

    try:
        onnx.checker.check_model(fixed, full_check=True)
    except Exception as exc:
        return f"the fixed graph fails onnx.checker: {_one_line(exc)}"
    try:
        onnx.shape_inference.infer_shapes(fixed, check_type=True, strict_mode=True, data_prop=True)
    except Exception as exc:
        return f"the fixed graph fails shape inference: {_one_line(exc)}"
    for kind in ("input", "output"):
        was = [vi.SerializeToString() for vi in getattr(original.graph, kind)]
        now = [vi.SerializeToString() for vi in getattr(fixed.graph, kind)]
        if was != now:
            return f"the fixed graph's {kind}s differ from the model's"
    return ""


def _copy(model: ModelProto) -> ModelProto:
    from onnx import ModelProto

    copy = ModelProto()
    copy.CopyFrom(model)
    return copy


def _one_line(exc: BaseException, limit: int = 300) -> str:
    text = " ".join(str(exc).split())
    return (text[:limit] + "...") if len(text) > limit else text or type(exc).__name__
