"""README.md as the tests read it: its sections, ``bash`` blocks and command lines."""
from __future__ import annotations

import re
from pathlib import Path

__all__ = ["README", "section", "bash_blocks", "command_lines"]

README = Path(__file__).resolve().parents[2] / "README.md"


def section(title: str, text: str | None = None) -> str:
    """The text of the section whose ``## `` heading starts with `title` (to the next one)."""
    text = README.read_text() if text is None else text
    parts = text.split(f"## {title}", 1)
    assert len(parts) == 2, f"README has no section `## {title}`"
    return parts[1].split("\n## ", 1)[0]


def bash_blocks(text: str | None = None) -> list[str]:
    """The contents of the ```` ```bash ```` blocks of `text` (default: all of README)."""
    text = README.read_text() if text is None else text
    return re.findall(r"```bash\n(.*?)\n```", text, flags=re.S)


def command_lines(block: str) -> list[str]:
    """The lines of a block with trailing comments and blank lines dropped."""
    lines = [re.sub(r"\s+#.*$", "", ln).strip() for ln in block.splitlines()]
    return [ln for ln in lines if ln]
