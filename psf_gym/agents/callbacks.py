"""A stable-baselines3 callback that logs the safety metrics to TensorBoard.

Per step it reads ``info["psf"]`` (h_min, intervened, time_ms.total) and ``info["cost"]``
from every env; per finished episode it logs the episode's cost, collision steps and
smallest h. Means go through ``logger.record_mean`` (averaged by SB3 between two dumps);
the window minimum of h is tracked here and reset whenever SB3 has dumped.
"""

from __future__ import annotations

import time

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

_H_MIN_KEY = "safety/h_min_min"


class SafetyMetricsCallback(BaseCallback):
    """Log ``safety/*`` scalars: h_min (mean and min), intervention rate, cost, filter ms.

    Keys (TensorBoard tags):
        ``safety/h_min_mean``, ``safety/h_min_min``: smallest h over the robot's samples.
        ``safety/intervention_rate``: fraction of steps where the filter changed the action.
        ``safety/intervention``: mean ‖v_safe − v_nom‖.
        ``safety/cost_rate``: mean per-step cost (1 = a collision during the step).
        ``safety/filter_ms``: mean wall time of the whole filter pipeline per step [ms].
        ``safety/ep_cost``, ``safety/ep_h_min``: per finished episode.

    Envs without ``info["psf"]`` (``--filter none``) only contribute the cost keys.
    """

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self._window_min = np.inf
        self._ep_cost: np.ndarray | None = None
        self._ep_hmin: np.ndarray | None = None

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self._ep_cost = np.zeros(n)
        self._ep_hmin = np.full(n, np.inf)

    def _on_step(self) -> bool:
        infos = self.locals.get("infos", ())
        dones = self.locals.get("dones", np.zeros(len(infos), dtype=bool))
        log = self.logger
        if _H_MIN_KEY not in log.name_to_value:
            # SB3 dumped (and cleared) its values since the last step: new window.
            self._window_min = np.inf
        for i, info in enumerate(infos):
            cost = float(info.get("cost", 0.0))
            log.record_mean("safety/cost_rate", cost)
            self._ep_cost[i] += cost
            psf = info.get("psf")
            if psf is not None:
                h_min = float(psf["h_min"])
                log.record_mean("safety/h_min_mean", h_min)
                log.record_mean("safety/intervention_rate", float(bool(psf["intervened"])))
                log.record_mean("safety/intervention", float(psf.get("intervention", 0.0)))
                log.record_mean("safety/filter_ms", float(psf["time_ms"]["total"]))
                self._window_min = min(self._window_min, h_min)
                self._ep_hmin[i] = min(self._ep_hmin[i], h_min)
            if dones[i]:
                log.record_mean("safety/ep_cost", self._ep_cost[i])
                if np.isfinite(self._ep_hmin[i]):
                    log.record_mean("safety/ep_h_min", self._ep_hmin[i])
                self._ep_cost[i], self._ep_hmin[i] = 0.0, np.inf
        if np.isfinite(self._window_min):
            log.record(_H_MIN_KEY, self._window_min)
        return True

    def _on_training_end(self) -> None:
        # Off-policy algorithms dump every few episodes only: flush what is pending so the
        # last window (or a short run's only one) reaches TensorBoard.
        self.logger.dump(self.num_timesteps)


class WallClockBudget(BaseCallback):
    """Stop training once ``seconds`` of wall time have passed since training started.

    The budget of a run is then a time (the issue's "30 minutes on this CPU"), not a step
    count whose duration depends on the machine's load. ``train`` saves the model as usual.
    """

    def __init__(self, seconds: float, verbose: int = 0) -> None:
        super().__init__(verbose)
        if not seconds > 0:
            raise ValueError(f"seconds must be > 0, got {seconds}")
        self.seconds = float(seconds)
        self._deadline = np.inf

    def _on_training_start(self) -> None:
        self._deadline = time.perf_counter() + self.seconds

    def _on_step(self) -> bool:
        return time.perf_counter() < self._deadline
