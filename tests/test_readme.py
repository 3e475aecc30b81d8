"""The README's Python snippets run as written (the front door stays true)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
# The self-contained snippets (those that import what they use; the others are fragments
# that continue one, e.g. the robosuite ids, which need the optional extra).
SNIPPETS = [b for b in re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"),
                                  re.S) if b.startswith(("import ", "from "))]


def test_the_readme_has_snippets():
    assert len(SNIPPETS) >= 2


@pytest.mark.parametrize("index", range(len(SNIPPETS)))
def test_readme_snippet_runs(index):
    exec(compile(SNIPPETS[index], f"README.md snippet {index}", "exec"), {"__name__": "readme"})
