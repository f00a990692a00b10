"""Ctrl-C while a command is still loading ends it as Ctrl-C during its run does: one line, exit 130.

A server stopped at once after it was started (a script, a test's end) meets SIGINT while its
modules are being imported; that is an interruption, not a traceback and exit 1.
"""

from __future__ import annotations

import pytest

from sdnloop.app import cli


def _interrupt(*_args, **_kwargs):
    raise KeyboardInterrupt


@pytest.mark.parametrize("where", ["build_parser", "_function"])
def test_ctrl_c_while_the_command_loads_is_one_line_and_exit_130(where, monkeypatch, capsys):
    monkeypatch.setattr(cli, where, _interrupt)
    assert cli.main(["info", "some.mcap"]) == 130
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == "sdnloop info: interrupted while starting\n"


def test_ctrl_c_during_the_run_is_one_line_and_exit_130(monkeypatch, capsys):
    real = cli._function
    monkeypatch.setattr(cli, "_function", lambda module, name, **kw: _interrupt if name.startswith("run_")
                        else real(module, name, **kw))
    assert cli.main(["info", "some.mcap"]) == 130
    assert capsys.readouterr().err == "sdnloop info: interrupted\n"
