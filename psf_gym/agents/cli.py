"""The ``psf-gym`` command: ``train``, ``evaluate``, ``demo`` and ``bench``.

Errors a user can cause (unknown env id or algorithm, a missing or mismatched model file,
bad option values) end as one line on stderr and a non-zero exit code, never a traceback:
exit 2 for usage errors, 1 for failures at run time, 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from psf_gym.agents import config as C
from psf_gym.errors import PSFError

PROG = "psf-gym"


class UsageError(Exception):
    """A command-line usage error (reported in one line, exit code 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse would print the usage block and sys.exit(2)
        raise UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with one subcommand per config dataclass."""
    parser = _Parser(prog=PROG, description="RL for manipulation under full-body safety.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, cls, text in (
        ("train", C.TrainConfig, "train an SB3 policy with the filter on or off"),
        ("evaluate", C.EvaluateConfig, "evaluate a model or a scripted controller"),
        ("demo", C.DemoConfig, "scripted controllers, filter on/off, both scenes, report"),
        ("bench", C.BenchConfig, "run the benchmarks and print their tables"),
    ):
        p = sub.add_parser(name, help=text, description=cls.__doc__)
        C.add_arguments(p, cls)
        p.set_defaults(config_cls=cls)
    return parser


def _run(command: str, cfg: object) -> int:
    if command == "train":
        from psf_gym.agents.train import train

        res = train(cfg)
        print(f"model: {res.model_path}  config: {res.config_path}  "
              f"({res.wall_time:.0f} s, {res.steps_per_second:.0f} steps/s)")
        return 0
    if command == "evaluate":
        from psf_gym.agents.evaluate import evaluate

        res = evaluate(cfg)
        print(f"results: {res.path}")
        return 0
    if command == "demo":
        from psf_gym.agents.demo import demo

        demo(cfg)
        return 0
    from psf_gym.agents.bench import run_benchmarks

    return 1 if run_benchmarks(cfg).failed else 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``psf-gym`` console script; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help / --version exit through argparse
        return int(exc.code or 0)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        cfg = C.from_args(args.config_cls, args)
    except (PSFError, ValueError) as exc:
        print(f"error: {PROG} {args.command}: {exc}", file=sys.stderr)
        return 2
    try:
        return _run(args.command, cfg)
    except KeyboardInterrupt:
        print(f"error: {PROG} {args.command}: interrupted", file=sys.stderr)
        return 130
    except (PSFError, ValueError, FileNotFoundError) as exc:
        print(f"error: {PROG} {args.command}: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:
        # gymnasium's own errors (e.g. a broken registration) are not ValueErrors.
        import gymnasium

        if isinstance(exc, gymnasium.error.Error):
            print(f"error: {PROG} {args.command}: {exc}", file=sys.stderr)
            return 1
        raise
