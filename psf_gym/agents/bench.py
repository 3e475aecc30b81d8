"""``psf-gym bench``: run the repository's ``benchmarks/bench_*.py`` and collect their figures.

Each script exposes ``main()`` which prints its own table (medians and a same-run ratio to
its baseline) and returns a dict of figures. Scripts are imported by path, so they need not
be a package; those that do not exist (yet) are listed as skipped.
"""

from __future__ import annotations

import importlib.util
import inspect
import json
import sys
import time
import traceback
from pathlib import Path
from typing import Any, NamedTuple

from psf_gym.agents.config import BENCHMARKS, BenchConfig


class BenchResult(NamedTuple):
    """Figures per benchmark name, plus which were skipped or failed (with the reason)."""

    figures: dict[str, Any]
    skipped: list[str]
    failed: dict[str, str]


def benchmarks_dir() -> Path:
    """The ``benchmarks/`` folder next to the package (editable install / checkout)."""
    import psf_gym

    return Path(psf_gym.__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(path: Path) -> Any:
    """Import ``path`` as a module without touching ``sys.path``."""
    spec = importlib.util.spec_from_file_location(f"psf_gym_bench_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise FileNotFoundError(f"cannot import benchmark {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _accepts(func: Any, name: str) -> bool:
    try:
        return name in inspect.signature(func).parameters
    except (TypeError, ValueError):
        return False


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix or "value": d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        out.update(_flatten(v, key) if isinstance(v, dict) else {key: v})
    return out


def run_benchmarks(cfg: BenchConfig) -> BenchResult:
    """Run the selected benchmarks in order, printing their tables as they go.

    Raises:
        FileNotFoundError: The benchmarks folder, or an explicitly requested script, is missing.
    """
    folder = Path(cfg.dir) if cfg.dir else benchmarks_dir()
    if not folder.is_dir():
        raise FileNotFoundError(f"benchmarks folder not found: {folder} (use --dir)")
    if hasattr(sys.stdout, "reconfigure"):  # tables appear as they come, even through a pipe
        sys.stdout.reconfigure(line_buffering=True)
    names = cfg.only or BENCHMARKS
    figures: dict[str, Any] = {}
    skipped: list[str] = []
    failed: dict[str, str] = {}
    for name in names:
        path = folder / f"bench_{name}.py"
        if not path.is_file():
            if cfg.only:
                raise FileNotFoundError(f"benchmark script not found: {path}")
            skipped.append(name)
            continue
        print(f"\n=== bench_{name} ({path}) ===", flush=True)
        argv, sys.argv = sys.argv, [str(path)]  # scripts may parse sys.argv
        start = time.perf_counter()
        try:
            main = load_benchmark(path).main
            kwargs = {"quick": True} if cfg.quick and _accepts(main, "quick") else {}
            figures[name] = main(**kwargs)
        except Exception as exc:  # one broken benchmark must not hide the others
            failed[name] = f"{type(exc).__name__}: {exc}"
            traceback.print_exc()
        finally:
            sys.argv = argv
        print(f"(bench_{name}: {time.perf_counter() - start:.1f} s)", flush=True)
    _print_overview(figures, skipped, failed)
    if cfg.json:
        Path(cfg.json).write_text(json.dumps(
            {"figures": figures, "skipped": skipped, "failed": failed}, indent=2, default=str))
    return BenchResult(figures, skipped, failed)


def _print_overview(figures: dict[str, Any], skipped: list[str], failed: dict[str, str]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="psf-gym bench: figures returned by each main()", header_style="bold")
    table.add_column("benchmark")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for name, figs in figures.items():
        for key, value in _flatten(figs).items():
            shown = f"{value:.4g}" if isinstance(value, float) else str(value)
            table.add_row(name, key, shown)
    for name in skipped:
        table.add_row(name, "skipped", "no script")
    for name, why in failed.items():
        table.add_row(name, "FAILED", why[:80])
    Console(width=120).print(table)
