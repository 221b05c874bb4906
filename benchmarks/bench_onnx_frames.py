"""onnxruntime per frame: encoder.onnx + dense.onnx of each model, interleaved, with the dense graphs' FLOPs.

For each (model, preset) an export directory is used (``--exports DIR``: ``DIR/MODEL-PRESET``, made with
`tp export MODEL --preset PRESET` if missing, untrained, seed 0). Both graphs are loaded with
tp_plugin.runtime.GraphSession (the runtime's session options) and fed one synthetic `paper` scan
(encoder) and its BEV (dense; TimePillars also gets a warm tanh-bounded h_prev and the motion input of a
25 m/s, 0.028 rad/scan motion: the gate maps its runtime computes on the host, or the ego map of an export
without host gates). The host's motion input is timed too ("host ms": `StreamingDetector`'s own call) and
counted in the frame. Each repeat runs every model once, in turn (interleaved, so a load change hits all of
them alike); the tables give medians over the repeats.

FLOPs are counted from the ONNX graph (shape inference): Conv / ConvTranspose 2 x MACs, elementwise ops
one per output element (Relu, Add, Mul, Sigmoid, ...), data movement (Concat, Slice) none. The GEMM
rate is torch.mm of two 2048 x 2048 fp32 matrices on the same threads, measured in the same run.

``--profile`` adds onnxruntime's node profile (SessionOptions.enable_profiling) of each model's dense
graph, grouped into backbone, 1x1 projection, motion compensation (gates: the nodes that read only the
motion input, i.e. the gate repeat convs, and with an `ego_map` input the gate arithmetic; shifts: the
shift-warp data path on h_prev), ConvGRU and head.

    .venv/bin/python benchmarks/bench_onnx_frames.py [--presets zod-120m lite-120m] [--models ...]
        [--repeats 7] [--threads 2] [--exports /tmp/tpw/exp] [--profile] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

MODELS = ("pointpillars", "mf_pointpillars", "timepillars")
PRESETS = ("zod-120m", "lite-120m")
MOTION = (0.9996, -0.028, 0.028, 0.9996, -2.5, 0.05)  # ~25 m/s, 0.028 rad yaw per scan (bench_models.py)
ELEMENTWISE = {"Relu", "Add", "Sub", "Mul", "Div", "Sigmoid", "Tanh", "Clip", "LeakyRelu", "Max", "Min",
               "Neg", "Abs", "Exp", "BatchNormalization"}
REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------
# exports and inputs
# ---------------------------------------------------------------------------------------------
def export_dir(root: Path, model: str, preset: str) -> Path:
    out = root / f"{model}-{preset}"
    if not (out / "manifest.json").exists():
        tp = Path(sys.executable).with_name("tp")
        subprocess.run([str(tp), "export", model, "--preset", preset, "--out", str(out)], check=True,
                       stdout=subprocess.DEVNULL)
    return out


class Graphs:
    """The two sessions of one export and the feeds of one frame."""

    def __init__(self, directory: Path, threads: int, scan: Any) -> None:
        from tp_plugin.runtime import StreamingDetector

        det = StreamingDetector(directory, threads=threads)
        self.detector = det
        self.encoder, self.dense = det.encoder, det.dense
        points, mask = det.encoder_inputs(scan)
        self.enc_feeds = {"points": points, "mask": mask}
        bev = det.encoder.run(**self.enc_feeds)["bev"]
        self.dense_feeds: dict[str, np.ndarray] = {"bev": bev}
        if det.mode == "hidden":
            rng = np.random.default_rng(0)
            self.dense_feeds["h_prev"] = np.tanh(rng.standard_normal(det.dense.input_shape("h_prev"))).astype(
                np.float32)
            r11, r12, r21, r22, tx, ty = MOTION
            self.relative = np.array([[r11, r12, 0, tx], [r21, r22, 0, ty], [0, 0, 1, 0], [0, 0, 0, 1]])
            name, motion = det.motion_input(self.relative)
            self.dense_feeds[name] = motion
        self.valid = int(mask.sum())

    def run_host(self) -> float:
        """The host's motion input of the frame (gate maps or ego map), as the runtime computes it; 0 if stateless."""
        if self.detector.mode != "hidden":
            return 0.0
        t0 = time.perf_counter()
        self.detector.motion_input(self.relative)
        return time.perf_counter() - t0

    def run_encoder(self) -> float:
        t0 = time.perf_counter()
        self.encoder.session.run(None, self.enc_feeds)
        return time.perf_counter() - t0

    def run_dense(self) -> float:
        t0 = time.perf_counter()
        self.dense.session.run(None, self.dense_feeds)
        return time.perf_counter() - t0


class EgoMapBaseline:
    """A TimePillars dense.onnx of an earlier export format that takes ``ego_map`` (the gate arithmetic in
    the graph), fed like `of`'s dense graph: the same bev and h_prev, the runtime's ego map of the motion.

    Its folder's manifest is not read (the runtime refuses older formats); only dense.onnx is loaded, and
    its host step is the ego map. Encoder time is `of`'s (the same graph and feed).
    """

    def __init__(self, path: Path, threads: int, of: Graphs) -> None:
        import onnxruntime as ort

        from tp_plugin.runtime.egomotion import ego_map
        from tp_plugin.runtime.session import session_options

        self.session = ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])
        names = [i.name for i in self.session.get_inputs()]
        if names != ["bev", "h_prev", "ego_map"]:
            raise SystemExit(f"--ego-map-baseline {path}: inputs {names}, expected bev, h_prev, ego_map")
        grid, relative = of.detector.memory_grid, of.relative
        assert grid is not None
        self.make = lambda: ego_map(grid, relative, (1, 8, grid.nx, grid.ny))
        self.feeds = {"bev": of.dense_feeds["bev"], "h_prev": of.dense_feeds["h_prev"], "ego_map": self.make()}
        self.dense_feeds, self.valid, self.of = self.feeds, of.valid, of

    def run_encoder(self) -> float:
        return self.of.run_encoder()

    def run_host(self) -> float:
        t0 = time.perf_counter()
        self.make()
        return time.perf_counter() - t0

    def run_dense(self) -> float:
        t0 = time.perf_counter()
        self.session.run(None, self.feeds)
        return time.perf_counter() - t0


def block_pair(a: Graphs | EgoMapBaseline, b: Graphs | EgoMapBaseline, blocks: int) -> tuple[list[float], list[float]]:
    """Host + dense of a and b, each a median of 5 back-to-back runs per block, alternating which goes first."""
    out: tuple[list[float], list[float]] = ([], [])
    for block in range(blocks):
        order = ((0, a), (1, b)) if block % 2 else ((1, b), (0, a))
        for i, g in order:
            out[i].append(statistics.median(g.run_host() + g.run_dense() for _ in range(5)) * 1e3)
    return out


def paper_scan(grid: Any) -> Any:
    from tp_plugin.runtime.sources import synthetic_sequence

    return synthetic_sequence(1, seed=0, grid=grid, preset="paper").scans[0]


# ---------------------------------------------------------------------------------------------
# FLOPs from the graph
# ---------------------------------------------------------------------------------------------
def _shapes(model: Any) -> dict[str, tuple[int, ...]]:
    import onnx

    inferred = onnx.shape_inference.infer_shapes(model)
    g = inferred.graph
    out = {}
    for v in [*g.input, *g.output, *g.value_info]:
        out[v.name] = tuple(d.dim_value for d in v.type.tensor_type.shape.dim)
    for init in g.initializer:
        out[init.name] = tuple(init.dims)
    return out


def node_flops(model: Any) -> dict[str, float]:
    """FLOPs per node name of an ONNX model (Conv/ConvTranspose 2 x MACs, elementwise 1 per output)."""
    shapes = _shapes(model)
    flops: dict[str, float] = {}
    for node in model.graph.node:
        out = shapes.get(node.output[0], ())
        n_out = float(np.prod(out)) if out else 0.0
        if node.op_type == "Conv":
            w = shapes[node.input[1]]  # (Cout, Cin / group, kh, kw)
            macs = n_out * float(np.prod(w[1:]))
            flops[node.name] = 2 * macs
        elif node.op_type == "ConvTranspose":
            w = shapes[node.input[1]]  # (Cin, Cout / group, kh, kw)
            n_in = float(np.prod(shapes[node.input[0]]))
            flops[node.name] = 2 * n_in * float(np.prod(w[1:]))
        elif node.op_type in ELEMENTWISE:
            flops[node.name] = n_out
        else:
            flops[node.name] = 0.0
    return flops


# ---------------------------------------------------------------------------------------------
# grouping the dense graph's nodes
# ---------------------------------------------------------------------------------------------
def group_nodes(model: Any) -> dict[str, str]:
    """node name -> group, from which graph inputs each node depends on (works before and after ORT fusion).

    bev only: backbone, the last bev-only nodes feeding the recurrent part: projection; the motion input
    (motion_gates or ego_map) only: motion gates; h_prev without bev: motion shifts; bev and h_prev: ConvGRU
    up to h_new, the head after it.
    Single-pass models: the nodes after the backbone's last Concat are the head.
    """
    g = model.graph
    inputs = {i.name for i in g.input}
    producer = {o: n for n in g.node for o in n.output}
    deps: dict[str, frozenset[str]] = {}
    for name in inputs:
        deps[name] = frozenset([name])
    order = list(g.node)  # ONNX nodes are topologically sorted
    node_deps: dict[str, frozenset[str]] = {}
    for n in order:
        d: frozenset[str] = frozenset().union(*(deps.get(i, frozenset()) for i in n.input if i))
        node_deps[n.name] = d
        for o in n.output:
            deps[o] = d
    consumers: dict[str, list[Any]] = defaultdict(list)
    for n in order:
        for i in n.input:
            consumers[i].append(n)

    def ancestors(tensor: str) -> set[str]:
        seen: set[str] = set()
        stack = [tensor]
        while stack:
            t = stack.pop()
            n = producer.get(t)
            if n is None or n.name in seen:
                continue
            seen.add(n.name)
            stack.extend(i for i in n.input if i)
        return seen

    groups: dict[str, str] = {}
    if "h_prev" in inputs:
        gru = ancestors("h_new")
        for n in order:
            d = node_deps[n.name]
            if d == {"bev"}:
                mixed = any(node_deps[c.name] != {"bev"} for o in n.output for c in consumers[o])
                groups[n.name] = "projection" if mixed else "backbone"
            elif d in ({"ego_map"}, {"motion_gates"}):
                groups[n.name] = "motion gates"
            elif "bev" not in d:
                groups[n.name] = "motion shifts"
            else:
                groups[n.name] = "ConvGRU" if n.name in gru else "head"
        # the projection is the Conv feeding the recurrent part and the bev-only ops right before it
        # (the 1x1 conv, and ORT's reorders of its output); the ops between the deblocks' Concat and it too
        concat = [n for n in order if node_deps[n.name] == {"bev"} and n.op_type == "Concat"]
        if concat:
            after = _descendants(concat[-1], consumers)
            for name in after:
                if groups.get(name) == "backbone":
                    groups[name] = "projection"
    else:
        concat = [n for n in order if n.op_type == "Concat"]
        after = _descendants(concat[-1], consumers) if concat else set()
        for n in order:
            groups[n.name] = "head" if n.name in after else "backbone"
    return groups


def _descendants(node: Any, consumers: dict[str, list[Any]]) -> set[str]:
    seen: set[str] = set()
    stack = list(node.output)
    while stack:
        t = stack.pop()
        for c in consumers[t]:
            if c.name not in seen:
                seen.add(c.name)
                stack.extend(c.output)
    return seen


GROUPS = ("backbone", "projection", "motion gates", "motion shifts", "ConvGRU", "head")


def profile_dense(directory: Path, feeds: dict[str, np.ndarray], threads: int, runs: int) -> dict[str, Any]:
    """ms per group (median run) from onnxruntime's profiler on the optimised graph; plus op counts."""
    import onnx
    import onnxruntime as ort

    from tp_plugin.runtime.session import session_options

    with tempfile.TemporaryDirectory() as tmp:
        opt_path = Path(tmp) / "optimised.onnx"
        so = session_options(threads)
        so.optimized_model_filepath = str(opt_path)
        ort.InferenceSession(str(directory / "dense.onnx"), so, providers=["CPUExecutionProvider"])
        optimised = onnx.load(str(opt_path))
        groups = group_nodes(optimised)
        so = session_options(threads)
        so.enable_profiling = True
        so.profile_file_prefix = str(Path(tmp) / "prof")
        sess = ort.InferenceSession(str(directory / "dense.onnx"), so, providers=["CPUExecutionProvider"])
        sess.run(None, feeds)  # warm-up
        for _ in range(runs):
            sess.run(None, feeds)
        events = json.loads(Path(sess.end_profiling()).read_text())
    per_run: list[dict[str, float]] = []
    per_op: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for ev in events:
        if ev.get("cat") == "Session" and ev.get("name") == "model_run":
            per_run.append(defaultdict(float))
            per_run[-1]["total"] = ev["dur"] / 1e3
        if ev.get("cat") != "Node" or not ev["name"].endswith("_kernel_time") or not per_run:
            continue
        node = ev["name"][: -len("_kernel_time")]
        grp = groups.get(node, "other")
        per_run[-1][grp] += ev["dur"] / 1e3
        if len(per_run) > 1:  # not the warm-up
            per_op[grp][ev["args"].get("op_name", "?")] += ev["dur"] / 1e3
    per_run = per_run[1:]  # the warm-up
    ms = {k: statistics.median(r.get(k, 0.0) for r in per_run) for k in (*GROUPS, "other", "total")}
    n = max(len(per_run), 1)
    ops = {g: {op: t / n for op, t in sorted(v.items(), key=lambda kv: -kv[1])} for g, v in per_op.items()}
    counts: dict[str, int] = defaultdict(int)
    for name in groups.values():
        counts[name] += 1
    original = onnx.load(str(directory / "dense.onnx"))
    flops = node_flops(original)
    ogroups = group_nodes(original)
    gflops: dict[str, float] = defaultdict(float)
    for name, f in flops.items():
        gflops[ogroups[name]] += f / 1e9
    return {"ms": ms, "ops": ops, "nodes": dict(counts), "gflop": dict(gflops),
            "onnx_nodes": len(original.graph.node), "ort_nodes": len(optimised.graph.node)}


# ---------------------------------------------------------------------------------------------
# GEMM rate
# ---------------------------------------------------------------------------------------------
def gemm_gflops(threads: int, repeats: int = 7, n: int = 2048) -> float:
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - t0)
    torch.set_num_threads(old)
    return 2 * n**3 / statistics.median(times) / 1e9


# ---------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=list(MODELS))
    parser.add_argument("--presets", nargs="+", default=list(PRESETS))
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--exports", type=Path, default=Path(tempfile.gettempdir()) / "tp_bench_exports")
    parser.add_argument("--profile", action="store_true", help="node profile of each dense graph, grouped")
    parser.add_argument("--profile-runs", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="lite-120m only, 3 repeats, 3 profile runs")
    parser.add_argument("--ego-map-baseline", nargs=2, action="append", default=[], metavar=("PRESET", "DENSE"),
                        help="also time DENSE, a TimePillars dense.onnx of format 2 (ego_map input), beside "
                             "timepillars at PRESET (the before of the host gates)")
    parser.add_argument("--ab-blocks", type=int, default=20,
                        help="blocks of the back-to-back comparison with each --ego-map-baseline")
    args = parser.parse_args(argv)
    if args.quick:
        args.presets, args.repeats, args.profile_runs = ["lite-120m"], 3, 3
    import torch

    torch.set_num_threads(1)
    from tp_plugin.registries import load_builtins

    load_builtins()
    gemm = [gemm_gflops(args.threads)]
    graphs: dict[tuple[str, str], Graphs | EgoMapBaseline] = {}
    dirs: dict[tuple[str, str], Path] = {}
    for preset in args.presets:
        scan = None
        for model in args.models:
            dirs[model, preset] = export_dir(args.exports, model, preset)
            if scan is None:
                from tp_plugin.export.manifest import load_manifest

                scan = paper_scan(load_manifest(dirs[model, preset]).runtime.grid)
            graphs[model, preset] = Graphs(dirs[model, preset], args.threads, scan)
    for preset, dense_path in args.ego_map_baseline:
        of = graphs[("timepillars", preset)]
        assert isinstance(of, Graphs)
        graphs["timepillars (ego_map graph)", preset] = EgoMapBaseline(Path(dense_path), args.threads, of)
        dirs["timepillars (ego_map graph)", preset] = Path(dense_path).parent
    times: dict[tuple[str, str], dict[str, list[float]]] = {k: {"encoder": [], "host": [], "dense": []}
                                                           for k in graphs}
    for g in graphs.values():  # warm-up
        g.run_encoder()
        g.run_host()
        g.run_dense()
    for _ in range(args.repeats):
        for k, g in graphs.items():
            times[k]["encoder"].append(g.run_encoder() * 1e3)
            times[k]["host"].append(g.run_host() * 1e3)
            times[k]["dense"].append(g.run_dense() * 1e3)
            times[k].setdefault("frame", []).append(sum(times[k][s][-1] for s in ("encoder", "host", "dense")))
    gemm.append(gemm_gflops(args.threads))
    flops = {}
    import onnx

    for k, d in dirs.items():
        flops[k] = sum(node_flops(onnx.load(str(d / "dense.onnx"))).values()) / 1e9
    med = {k: {s: statistics.median(v) for s, v in t.items()} for k, t in times.items()}
    gemm_rate = statistics.median(gemm)
    load = os.getloadavg()[0]
    print(f"Command: `.venv/bin/python benchmarks/bench_onnx_frames.py {' '.join(argv)}`. Machine: "
          f"{platform.machine()}, {os.cpu_count()} cores shared with other jobs (load average {load:.1f} at the "
          f"end), onnxruntime {__import__('onnxruntime').__version__} CPUExecutionProvider, {args.threads} "
          f"intra-op threads; medians of {args.repeats} interleaved repeats after a warm-up. fp32 GEMM rate "
          f"(torch.mm 2048^2, {args.threads} threads, before/after): {gemm[0]:.1f} / {gemm[1]:.1f} GFLOP/s.\n")
    print("| model | preset | valid points | encoder ms | host ms | dense ms | frame ms | dense GFLOP | "
          "dense GFLOP/s | % of GEMM |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for k, m in med.items():
        rate = flops[k] / (m["dense"] / 1e3)
        print(f"| {k[0]} | {k[1]} | {graphs[k].valid:,} | {m['encoder']:.0f} | {m['host']:.1f} | {m['dense']:.0f} | "
              f"{m['frame']:.0f} | {flops[k]:.1f} | {rate:.1f} | {100 * rate / gemm_rate:.0f}% |")
    print()
    def ratio(a: tuple[str, str], b: tuple[str, str], stage: str) -> str:
        """median over the repeats of a / b (side by side), or '-' when a row is missing."""
        if a not in med or b not in med:
            return "-"
        return f"{statistics.median(x / y for x, y in zip(times[a][stage], times[b][stage], strict=True)):.2f}x"

    print("| preset | TP / PP frame | TP / PP dense | TP / PP dense FLOPs | MF / PP frame | TP (ego_map graph) / PP "
          "frame | TP / TP (ego_map graph) dense + host |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for preset in args.presets:
        pp, tp, mf = (("pointpillars", preset), ("timepillars", preset), ("mf_pointpillars", preset))
        old = ("timepillars (ego_map graph)", preset)
        if pp not in med or tp not in med:
            continue
        if old in med:
            for k in (tp, old):
                times[k]["dense+host"] = [d + h for d, h in zip(times[k]["dense"], times[k]["host"], strict=True)]
        print(f"| {preset} | {ratio(tp, pp, 'frame')} | {ratio(tp, pp, 'dense')} | {flops[tp] / flops[pp]:.2f}x | "
              f"{ratio(mf, pp, 'frame')} | {ratio(old, pp, 'frame')} | {ratio(tp, old, 'dense+host')} |")
    for preset, _ in args.ego_map_baseline:
        new, old = ("timepillars", preset), ("timepillars (ego_map graph)", preset)
        a, b = block_pair(graphs[new], graphs[old], args.ab_blocks)
        print(f"\n{preset}, host + dense back to back (blocks of 5 runs, the two graphs alternating, "
              f"{args.ab_blocks} blocks each): gate maps from the host {statistics.median(a):.1f} ms, ego_map graph "
              f"{statistics.median(b):.1f} ms, ratio {statistics.median(x / y for x, y in zip(a, b, strict=True)):.3f}")
    if args.profile:
        for k, d in dirs.items():
            prof = profile_dense(d, graphs[k].dense_feeds, args.threads, args.profile_runs)
            print(f"\n{k[0]} {k[1]} dense.onnx profile: {prof['onnx_nodes']} ONNX nodes -> {prof['ort_nodes']} "
                  f"after onnxruntime's optimisation; median of {args.profile_runs} profiled runs, "
                  f"model_run {prof['ms']['total']:.0f} ms\n")
            print("| group | ORT nodes | GFLOP | ms | % of kernel time | GFLOP/s | top ops (ms) |")
            print("|---|---:|---:|---:|---:|---:|---|")
            kernel = sum(prof["ms"][g] for g in (*GROUPS, "other"))
            for grp in (*GROUPS, "other"):
                t = prof["ms"][grp]
                if t == 0 and not prof["nodes"].get(grp):
                    continue
                gf = prof["gflop"].get(grp, 0.0)
                top = ", ".join(f"{op} {v:.0f}" for op, v in list(prof["ops"].get(grp, {}).items())[:4])
                speed = f"{gf / (t / 1e3):.1f}" if t > 0 else "-"
                print(f"| {grp} | {prof['nodes'].get(grp, 0)} | {gf:.2f} | {t:.1f} | {100 * t / kernel:.0f}% | "
                      f"{speed} | {top} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
