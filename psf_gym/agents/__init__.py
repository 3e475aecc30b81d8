"""Training, evaluation, reports and the ``psf-gym`` command.

Configuration dataclasses (:mod:`~psf_gym.agents.config`) are cheap to import; the
functions below import stable-baselines3, torch and matplotlib only when called.
"""

from __future__ import annotations

from psf_gym.agents.config import BenchConfig, DemoConfig, EvaluateConfig, TrainConfig


def train(cfg: TrainConfig):
    """Train a policy; see :func:`psf_gym.agents.train.train`."""
    from psf_gym.agents.train import train as _train

    return _train(cfg)


def evaluate(cfg: EvaluateConfig):
    """Evaluate a model or controller; see :func:`psf_gym.agents.evaluate.evaluate`."""
    from psf_gym.agents.evaluate import evaluate as _evaluate

    return _evaluate(cfg)


def demo(cfg: DemoConfig):
    """Run the demo; see :func:`psf_gym.agents.demo.demo`."""
    from psf_gym.agents.demo import demo as _demo

    return _demo(cfg)


__all__ = [
    "BenchConfig", "DemoConfig", "EvaluateConfig", "TrainConfig", "demo", "evaluate", "train",
]
