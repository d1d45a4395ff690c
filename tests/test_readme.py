"""README's two commands exist, and CI runs exactly README's test command."""
from pathlib import Path

from support.readme import bash_blocks, section

ROOT = Path(__file__).resolve().parents[1]


def _commands():
    return bash_blocks(section("Two commands"))


def test_readme_has_exactly_two_commands():
    cmds = _commands()
    assert len(cmds) == 2
    assert all("\n" not in c for c in cmds)
    assert "pip install" in cmds[0] and "dea-twin" in cmds[0]
    assert "pytest" in cmds[1]


def test_ci_runs_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert _commands()[1] in ci
