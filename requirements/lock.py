"""The install lock: write it from a tested environment, check an environment against it.

    python requirements/lock.py write requirements/constraints.txt   # freeze the running environment
    python requirements/lock.py check requirements/constraints.txt   # installed == lock, or one line per difference
    python requirements/lock.py python requirements/constraints.txt  # this interpreter is the lock's Python
    python requirements/lock.py diff requirements/constraints.txt    # what differs, printed, never a failure

`make lock` runs `write` in the environment `make test-latest` has just tested; `make setup` installs with
`pip install -c` on the lock and then runs `python` (before) and `check` (after). Standard library only: it
runs before anything is installed. Torch's local version label (`+cpu`) is dropped in the lock, so that the
CPU and the CUDA build of the locked release both satisfy it; the CUDA build's runtime packages (nvidia-*,
triton) are then allowed beside the lock.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import sys
import tempfile
from datetime import date
from importlib import metadata
from pathlib import Path

PROJECT = "tp-plugin"
# packages the CUDA build of torch brings and the CPU build does not: allowed beside the lock
CUDA_RUNTIME = re.compile(r"^(nvidia-.*|triton|cuda-.*)$")
HEADER = "# python "


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def installed() -> dict[str, tuple[str, str]]:
    """canonical name -> (distribution name, version) of the running interpreter's environment."""
    out: dict[str, tuple[str, str]] = {}
    for dist in metadata.distributions():
        name = dist.metadata["Name"]
        if name and canonical(name) != PROJECT:
            out[canonical(name)] = (name, dist.version)
    return out


def read_lock(path: Path) -> tuple[str, dict[str, tuple[str, str]]]:
    """(the lock's Python as 'major.minor', canonical name -> (name, version)); a bad line is an error."""
    python, pins = "", {}
    for number, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.strip()
        if line.startswith(HEADER):
            python = line[len(HEADER):].split()[0]
        if not line or line.startswith("#"):
            continue
        match = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;#]+)", line)
        if match is None:
            raise SystemExit(f"lock: {path}:{number}: expected NAME==VERSION, got {line!r}")
        pins[canonical(match[1])] = (match[1], match[2])
    return python, pins


def public(version: str) -> str:
    """The version without its local label: 2.13.0+cpu -> 2.13.0."""
    return version.split("+", 1)[0]


def write(path: Path) -> int:
    env = installed()
    py = f"{sys.version_info.major}.{sys.version_info.minor}"
    lines = [
        f"{HEADER}{py} ({platform.python_implementation()} {platform.python_version()}, "
        f"{platform.system()} {platform.machine()})",
        "# The versions `make test-latest` resolved and tested; `make setup`, `make test` and .ci/run install these.",
        f"# Written by `make lock` (requirements/lock.py write) on {date.today().isoformat()}: do not edit by hand.",
        "# pyproject.toml keeps the ranges users of the library get; this file is what the suite passed with.",
        *(f"{name}=={public(version)}" for _, (name, version) in sorted(env.items())),
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write("\n".join(lines) + "\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    print(f"lock: wrote {path}: {len(env)} packages from Python {platform.python_version()}")
    return 0


def differences(path: Path) -> list[str]:
    """One line per difference between the running environment and the lock."""
    _, pins = read_lock(path)
    env = installed()
    out = []
    for key, (name, version) in sorted(pins.items()):
        if key not in env:
            out.append(f"{name}=={version} is locked but not installed")
        elif public(env[key][1]) != version:
            out.append(f"{name}: {env[key][1]} is installed, the lock has {version}")
    for key, (name, version) in sorted(env.items()):
        if key not in pins and not CUDA_RUNTIME.match(key):
            out.append(f"{name}=={version} is installed but not in the lock")
    return out


def check(path: Path) -> int:
    problems = differences(path)
    for line in problems:
        print(f"lock: {line}", file=sys.stderr)
    if problems:
        print(f"lock: the environment differs from {path} in {len(problems)} package(s); "
              "`make clean setup` reinstalls it", file=sys.stderr)
        return 1
    _, pins = read_lock(path)
    print(f"lock: the environment is {path}: {len(pins)} packages at their locked versions")
    return 0


def check_python(path: Path) -> int:
    python, _ = read_lock(path)
    here = f"{sys.version_info.major}.{sys.version_info.minor}"
    if python and python != here:
        print(f"lock: {path} was tested on Python {python}, this is Python {here}; "
              "`make setup LOCK=` installs within pyproject.toml's ranges instead", file=sys.stderr)
        return 1
    return 0


def diff(path: Path) -> int:
    problems = differences(path)
    print(f"lock: {len(problems)} difference(s) from {path}" + (":" if problems else ""))
    for line in problems:
        print(f"  {line}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="requirements/lock.py", description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=("write", "check", "python", "diff"))
    parser.add_argument("lock", type=Path)
    args = parser.parse_args(argv)
    if args.command != "write" and not args.lock.is_file():
        print(f"lock: no lock file {args.lock}", file=sys.stderr)
        return 2
    commands = {"write": write, "check": check, "python": check_python, "diff": diff}
    return commands[args.command](args.lock)


if __name__ == "__main__":
    sys.exit(main())
