"""Summary tables (rich on the terminal, Markdown in reports) and the report page.

A row is one (env, policy, filter) summary as produced by
:func:`psf_gym.agents.evaluate.mode_summary` plus ``env``, ``policy`` and ``filter`` keys.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple


def _pct(x: Any) -> str:
    return "–" if x is None else f"{100 * x:.0f}%"


def _num(fmt: str) -> Callable[[Any], str]:
    return lambda x: "–" if x is None else format(x, fmt)


COLUMNS: tuple[tuple[str, str, Callable[[Any], str]], ...] = (
    ("env", "env", lambda s: str(s).split("/")[-1]),
    ("policy", "policy", str),
    ("filter", "filter", str),
    ("episodes", "episodes", str),
    ("success_rate", "success", _pct),
    ("final_success_rate", "at end", _pct),
    ("collisions_per_episode", "collisions/ep", _num(".2f")),
    ("cost_per_episode", "cost/ep", _num(".2f")),
    ("min_true_distance_m", "min true dist [m]", _num("+.3f")),
    ("h_min", "h_min", _num(".3g")),
    ("intervention_rate", "intervention", _pct),
    ("filter_ms_median", "filter [ms]", _num(".2f")),
)


def table_cells(rows: Sequence[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """Headers and formatted cells of the summary table."""
    headers = [h for _, h, _ in COLUMNS]
    cells = [[fmt(r.get(k)) if k in r else "–" for k, _, fmt in COLUMNS] for r in rows]
    return headers, cells


def print_summary(rows: Sequence[dict[str, Any]], title: str = "psf-gym") -> None:
    """Print the summary table with rich."""
    from rich.console import Console
    from rich.table import Table

    headers, cells = table_cells(rows)
    table = Table(title=title, header_style="bold")
    for i, h in enumerate(headers):
        table.add_column(h, justify="left" if i < 3 else "right")
    for row in cells:
        table.add_row(*row)
    Console(width=max(160, len(title) + 4)).print(table)


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The summary table as GitHub Markdown."""
    headers, cells = table_cells(rows)
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(c) + " |" for c in cells]
    return "\n".join(lines)


class ReportSection(NamedTuple):
    """One evaluation in the report: a heading, its summary rows and its plot files."""

    title: str
    rows: list[dict[str, Any]]
    plots: list[Path]


def write_report(
    out: Path, sections: Sequence[ReportSection], *, title: str = "psf-gym report",
    intro: str = "", gif: Path | None = None, gif_note: str = "", footer: str = "",
) -> Path:
    """Write ``out/report.md``: the overall table, a GIF (or why not), then each section.

    Plot paths are written relative to ``out`` so the folder can be moved as a whole.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    parts = [f"# {title}", ""]
    if intro:
        parts += [intro, ""]
    parts += ["## Summary", "", markdown_table([r for s in sections for r in s.rows]), ""]
    parts += [
        "Success: the end effector reached the goal at some step; at end: it is there at the "
        "last step. Collisions/ep: steps with "
        "a true collision (MuJoCo distance < 0, every physics substep). min true dist: the "
        "smallest signed robot–obstacle distance. h_min: the smallest PSF value over the "
        "robot's movable samples. Intervention: fraction of steps the filter changed the "
        "action. Filter: median time of the whole PSF + QP pipeline per step.",
        "",
    ]
    if gif is not None:
        parts += ["## Rendering", "", f"![rollout]({Path(gif).relative_to(out).as_posix()})", ""]
    elif gif_note:
        parts += ["## Rendering", "", f"No GIF: {gif_note}.", ""]
    for sec in sections:
        parts += [f"## {sec.title}", "", markdown_table(sec.rows), ""]
        for p in sec.plots:
            rel = Path(p).resolve().relative_to(out.resolve()).as_posix()
            parts += [f"![{Path(p).stem}]({rel})", ""]
    if footer:
        parts += [footer, ""]
    path = out / "report.md"
    path.write_text("\n".join(parts))
    return path
