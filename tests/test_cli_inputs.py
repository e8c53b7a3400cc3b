"""Every `fo` option that takes a number or a path refuses bad input before any work.

Each case of ``tests/cli_cases.py`` runs in process through ``tools.cli.main``
in a sandbox directory: exit code 2, exactly one line on stderr naming the
option, no traceback, no file written or changed, bounded in time.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.cli_cases import CASES, Case, fill, make_sandbox, snapshot
from tools._args import count, finite, output_dir, output_file, socket_path
from tools.cli import main


@pytest.mark.timeout(30)
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_bad_input_is_one_line_naming_the_option(
        case: Case, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    values = make_sandbox(tmp_path)
    monkeypatch.chdir(tmp_path)
    before = snapshot(tmp_path)
    code = main(fill(case, values))
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert code == 2, captured.err
    assert len(lines) == 1, captured.err
    assert case.option in lines[0] and "Traceback" not in captured.err
    assert snapshot(tmp_path) == before  # nothing written, moved or lost


def test_the_types_accept_good_values(tmp_path: Path) -> None:
    assert finite(0, 10, lo_open=True)("2.5") == 2.5
    assert finite(1, 10, or_zero=True)("0") == 0.0
    assert count(1, 127)("127") == 127
    assert output_file(str(tmp_path / "new.fot")) == tmp_path / "new.fot"
    assert output_dir(str(tmp_path / "a" / "b")) == tmp_path / "a" / "b"  # creatable
    assert socket_path(str(tmp_path / "run" / "d.sock")).name == "d.sock"
    assert not (tmp_path / "a").exists() and not (tmp_path / "run").exists()


def test_help_still_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["dbc", "--help"]) == 0
    assert "--axes" in capsys.readouterr().out
