"""How the fault tests read the CLI's refusals (a helper module, not a test module: pytest puts
tests/ on the path): one ``carform: error:`` line, no traceback, exit status 2."""

from __future__ import annotations

import pytest

from carform_mj import cli


def one_error(stderr: str, *needles: str) -> str:
    """The one ``carform: error:`` line of ``stderr`` (no traceback), containing every needle."""
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.startswith("carform: error: ")]
    assert len(lines) == 1, stderr
    for needle in needles:
        assert needle in lines[0], f"{needle!r} not in {lines[0]!r}"
    return lines[0]


def cli_error(capsys: pytest.CaptureFixture[str], argv: list[str], *needles: str) -> str:
    """Run ``carform argv``; it must exit 2 with :func:`one_error`'s line, which is returned."""
    assert cli.main(argv) == 2
    return one_error(capsys.readouterr().err, *needles)
