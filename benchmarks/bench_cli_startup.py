"""Benchmark: wall time of `tp` commands that only read the registries (median of repeated runs).

    .venv/bin/python benchmarks/bench_cli_startup.py --repeats 5
    .venv/bin/python benchmarks/bench_cli_startup.py --repeats 5 --root /path/to/another/checkout

Each run is a fresh interpreter (`python -m tp_plugin.cli.main ARGS`, output discarded), timed from
the parent, so the numbers include interpreter start-up and every import the command makes. It also
says whether the command imported torch. `--root` runs another checkout's code (PYTHONPATH), to
compare two versions side by side on the same machine. `--bytecode` lets Python write and use its
bytecode cache (in a temporary folder, not the checkout) where the environment sets
PYTHONDONTWRITEBYTECODE, as an installed package would. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import os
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

PROBE = ("import sys\n"
         "from tp_plugin.cli.main import main\n"
         "import contextlib, io\n"
         "with contextlib.redirect_stdout(io.StringIO()): main(sys.argv[1:])\n"
         "print('torch' in sys.modules)")


def run_once(args: tuple[str, ...], env: dict[str, str], cwd: str) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "tp_plugin.cli.main", *args], env=env, cwd=cwd, check=False,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def imports_torch(args: tuple[str, ...], env: dict[str, str], cwd: str) -> bool:
    done = subprocess.run([sys.executable, "-c", PROBE, *args], env=env, cwd=cwd, capture_output=True, text=True,
                          check=False)
    return done.stdout.strip().splitlines()[-1:] == ["True"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1],
                        help="the checkout whose code runs (default: this one)")
    parser.add_argument("--bytecode", action="store_true",
                        help="write and use .pyc files (in a temporary PYTHONPYCACHEPREFIX)")
    args = parser.parse_args()
    root = args.root.resolve()
    env = {**os.environ, "PYTHONPATH": str(root)}
    cache = tempfile.TemporaryDirectory(prefix="tp-bench-pyc-")
    if args.bytecode:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = cache.name
    no_pyc = env.get("PYTHONDONTWRITEBYTECODE", "")
    bytecode = "bytecode cached" if args.bytecode else f"PYTHONDONTWRITEBYTECODE={no_pyc}"
    print(f"root: {root}, {args.repeats} runs each, python {sys.version.split()[0]}, {bytecode}\n")
    print("| command | median (s) | min (s) | max (s) | imports torch |")
    print("|---|---|---|---|---|")
    for command in COMMANDS:
        run_once(command, env, str(root))  # warm the file cache
        times = [run_once(command, env, str(root)) for _ in range(args.repeats)]
        print(f"| `tp {' '.join(command)}` | {statistics.median(times):.3f} | {min(times):.3f} | {max(times):.3f} "
              f"| {'yes' if imports_torch(command, env, str(root)) else 'no'} |")
    cache.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
