"""Benchmark: wall time of `tp` commands that only read the registries (median of repeated runs).

    .venv/bin/python benchmarks/bench_cli_startup.py --repeats 5
    .venv/bin/python benchmarks/bench_cli_startup.py --repeats 5 --root /path/to/another/checkout
    .venv/bin/python benchmarks/bench_cli_startup.py --repeats 9 --bytecode --baseline /path/to/old/checkout

Each run is a fresh interpreter (`python -m tp_plugin.cli.main ARGS`, output discarded), timed from
the parent, so the numbers include interpreter start-up and every import the command makes. It also
says which heavy modules (torch, numpy, pydantic, onnx, ...) the command imported. `--root` runs
another checkout's code (PYTHONPATH). `--baseline` times a second checkout too, its runs interleaved
with `--root`'s (one of each in turn, so a load that comes and goes on a shared machine hits both
alike), and prints both medians side by side. `--bytecode` lets Python write and use its bytecode
cache (in a temporary folder, not the checkout) where the environment sets PYTHONDONTWRITEBYTECODE,
as an installed package would. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMMANDS = (
    ("list",),
    ("list", "--all", "--json"),
    ("show", "pointpillars", "--schema"),
    ("show", "timepillars", "--preset", "lite-120m"),
    ("--help",),
)

HEAVY = ("torch", "numpy", "pydantic", "onnx", "onnxruntime", "importlib.metadata")
"""Modules worth naming when a command imports them (importlib.metadata: the plugins' entry points)."""

PROBE = ("import sys\n"
         "from tp_plugin.cli.main import main\n"
         "import contextlib, io\n"
         "with contextlib.redirect_stdout(io.StringIO()): main(sys.argv[1:])\n"
         f"print('HEAVY:' + ','.join(m for m in {HEAVY!r} if m in sys.modules))")


def run_once(args: tuple[str, ...], env: dict[str, str], cwd: str) -> tuple[float, float]:
    """(wall, CPU) seconds of one run; the CPU time (user + system of the child) hardly moves with the load
    of other jobs on a shared machine, where the wall time can double."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "tp_plugin.cli.main", *args], env=env, cwd=cwd, check=False,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def heavy_imports(args: tuple[str, ...], env: dict[str, str], cwd: str) -> list[str]:
    """The HEAVY modules the command imports."""
    done = subprocess.run([sys.executable, "-c", PROBE, *args], env=env, cwd=cwd, capture_output=True, text=True,
                          check=False)
    last = [line for line in done.stdout.splitlines() if line.startswith("HEAVY:")][-1:]
    return [m for m in last[0].removeprefix("HEAVY:").split(",") if m] if last else ["?"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1],
                        help="the checkout whose code runs (default: this one)")
    parser.add_argument("--baseline", type=Path, default=None,
                        help="another checkout to time too, interleaved with --root (before/after in one run)")
    parser.add_argument("--bytecode", action="store_true",
                        help="write and use .pyc files (in a temporary PYTHONPYCACHEPREFIX)")
    args = parser.parse_args()
    roots = [args.root.resolve()] + ([args.baseline.resolve()] if args.baseline else [])
    cache = tempfile.TemporaryDirectory(prefix="tp-bench-pyc-")
    envs = []
    for root in roots:  # one bytecode folder per checkout: PYTHONPYCACHEPREFIX mirrors the source path
        env = {**os.environ, "PYTHONPATH": str(root)}
        if args.bytecode:
            env.pop("PYTHONDONTWRITEBYTECODE", None)
            env["PYTHONPYCACHEPREFIX"] = cache.name
        envs.append(env)
    no_pyc = envs[0].get("PYTHONDONTWRITEBYTECODE", "")
    bytecode = "bytecode cached" if args.bytecode else f"PYTHONDONTWRITEBYTECODE={no_pyc}"
    against = f", baseline: {roots[1]} (runs interleaved)" if args.baseline else ""
    print(f"root: {roots[0]}{against}, {args.repeats} runs each, python {sys.version.split()[0]}, {bytecode}\n")
    print(f"load average before: {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs)\n")
    if args.baseline:
        print("| command | baseline wall median (s) | wall median (s) | wall min-max (s) | baseline CPU median (s) "
              "| CPU median (s) | imports |")
        print("|---|---|---|---|---|---|---|")
    else:
        print("| command | wall median (s) | wall min-max (s) | CPU median (s) | imports |")
        print("|---|---|---|---|---|")
    for command in COMMANDS:
        walls: list[list[float]] = [[] for _ in roots]
        cpus: list[list[float]] = [[] for _ in roots]
        for env, root in zip(envs, roots, strict=True):
            run_once(command, env, str(root))  # warm the file (and bytecode) cache
        for _ in range(args.repeats):
            for i, (env, root) in enumerate(zip(envs, roots, strict=True)):
                wall, cpu = run_once(command, env, str(root))
                walls[i].append(wall)
                cpus[i].append(cpu)
        heavy = ", ".join(heavy_imports(command, envs[0], str(roots[0]))) or "none"
        wall_range = f"{min(walls[0]):.3f}-{max(walls[0]):.3f}"
        mine = f"{statistics.median(walls[0]):.3f} | {wall_range} | {statistics.median(cpus[0]):.3f}"
        if args.baseline:
            mine = (f"{statistics.median(walls[1]):.3f} | {statistics.median(walls[0]):.3f} | {wall_range} "
                    f"| {statistics.median(cpus[1]):.3f} | {statistics.median(cpus[0]):.3f}")
        print(f"| `tp {' '.join(command)}` | {mine} | {heavy} |")
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")
    cache.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
