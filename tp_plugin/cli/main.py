"""`tp`: the command line. Each subcommand is a module of this package with register() and run().

`tp COMMAND ...` imports and registers only COMMAND's module (`make_parser(COMMAND)`): `tp list` does
not pay for the argument parsers, and imports, of the other commands. `tp --help`, `tp` alone and an
unknown command build every subcommand's parser, so the help lists them all.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from tp_plugin import __version__

from .errors import CLIError, drop_stdout

COMMANDS = {
    "list": "list_cmd",
    "weights": "weights_cmd",
    "show": "show",
    "build": "build",
    "train": "train_cmd",
    "eval": "eval_cmd",
    "calibrate": "calibrate_cmd",
    "viz": "viz",
    "export": "export_cmd",
    "run": "run_cmd",
    "data": "data_cmd",
    "demo": "demo",
}
"""Subcommand -> the module of this package that registers it (in `tp --help` order)."""


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line and exits 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


LINT = "lint"
"""`tp lint ARGS` is `tp-lint ARGS` (constraints.cli.main): the same arguments, output and exit codes."""


def make_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The `tp` parser with every subcommand, or only `command`'s (one of COMMANDS: its module alone is imported)."""
    parser = _Parser(prog="tp", description="TimePillars model zoo: build, export, lint, run, evaluate.")
    parser.add_argument("--version", action="version", version=f"tp-plugin {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in [command] if command in COMMANDS else COMMANDS:
        importlib.import_module(f"tp_plugin.cli.{COMMANDS[name]}").register(sub)
    if command not in COMMANDS:
        # listed for --help only: main() hands `tp lint ...` to tp-lint before this parser sees it
        sub.add_parser(LINT, help="lint an ONNX graph for the DLA/TensorRT (the same as tp-lint)", add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    arguments = list(sys.argv[1:] if argv is None else argv)
    if arguments[:1] == [LINT]:
        from constraints.cli import main as lint_main

        return lint_main(arguments[1:])
    try:  # a Ctrl-C while the parser is built or reads the arguments ends like one during a command
        parser = make_parser(arguments[0] if arguments and arguments[0] in COMMANDS else None)
        args = parser.parse_args(arguments)
    except SystemExit as exc:  # --help and --version (0), usage errors (2): a return code, as for commands
        return exc.code if isinstance(exc.code, int) else 2
    except KeyboardInterrupt:
        print("tp: interrupted", file=sys.stderr)
        return 130
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    from registry import RegistryError  # pydantic: imported once a command runs, not for --help

    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a reader that has gone (`| head`) shows here, not in the interpreter's last flush
        return code
    except CLIError as exc:
        print(f"tp {args.command}: error: {exc}", file=sys.stderr)
        return exc.code
    except RegistryError as exc:
        print(f"tp {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tp {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader stopped early; commands write their files before they print
        drop_stdout()
        return 0


if __name__ == "__main__":
    sys.exit(main())
