"""Ctrl-C while `tp` builds its parser ends like one during a command: one line, exit 130."""

from __future__ import annotations

import pytest

from tp_plugin.cli import main as cli_main


def test_ctrl_c_during_start_up_is_one_line_and_130(monkeypatch, capsys):
    def interrupted(command: str | None = None) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(cli_main, "make_parser", interrupted)
    assert cli_main.main(["list"]) == 130
    err = capsys.readouterr().err
    assert err == "tp: interrupted\n"


@pytest.mark.parametrize("argv", [["list"], ["--help"]])
def test_start_up_still_works(argv, capsys):
    assert cli_main.main(argv) == 0
    assert capsys.readouterr().out
