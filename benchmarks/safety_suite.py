"""The large safety-violation suite: many seeds, both scenes, both control modes.

Every adversarial controller of :mod:`psf_gym.controllers` runs with the PSF filter on and
off; safety is judged by the environment's true ``min_distance`` at every physics substep.
Prints, per scene / control mode / filter setting: episodes, collision episodes, fallback
steps, smallest true distance reached, and the goal controller's success rate. Writes the
episodes to a JSON file.

Run: ``python benchmarks/safety_suite.py --seeds 50 [--out reports/safety_suite.json]``;
``--obstacle-arm ur5e --scenes dynamic`` runs the dynamic scene with robosuite's UR5e as the
obstacle arm (needs robosuite's assets: run it with the robosuite venv's python).
``--warm-tol``, ``--dynamic-resolution`` and ``--filters on`` compare warm Poisson tolerances
of the moving scene at a given grid (e.g. the wrapper's 2 cm default) with the filter on.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from tqdm import tqdm

from psf_gym.envs import ENV_IDS
from psf_gym.safety_suite import make_filtered_env, run_episode, summarize

CLUTTER, DYNAMIC = ENV_IDS
PLAN = {
    CLUTTER: ("adversarial:ee_into_obstacle", "adversarial:link_to_obstacle",
              "adversarial:random", "adversarial:sweep", "goal"),
    DYNAMIC: ("adversarial:still", "adversarial:ee_into_obstacle", "adversarial:random"),
}
RESOLUTION = {CLUTTER: 0.02, DYNAMIC: 0.04}


def main(seeds: int = 20, controls: tuple[str, ...] = ("kinematic", "dynamic"),
         out: str | None = None, max_steps: int = 300, first_seed: int = 0,
         obstacle_arm: str = "simple", scenes: tuple[str, ...] = ("clutter", "dynamic"),
         filters: tuple[bool, ...] = (True, False), warm_tol: float | None = None,
         dynamic_resolution: float | None = None) -> dict:
    """Run the suite; print the table and return the summaries (see the module docstring).

    Args:
        warm_tol: ``PSFSafetyWrapper(warm_tol=...)`` of every run (None: its default).
        dynamic_resolution: Grid cell of the moving scene [m] (None: :data:`RESOLUTION`).
    """
    episodes = []
    start = time.perf_counter()
    chosen = [e for e, name in ((CLUTTER, "clutter"), (DYNAMIC, "dynamic")) if name in scenes]
    jobs = [(e, c, f, ctl) for e in chosen for ctl in controls for f in filters
            for c in PLAN[e]]
    resolution = dict(RESOLUTION)
    if dynamic_resolution is not None:
        resolution[DYNAMIC] = float(dynamic_resolution)
    extra = {} if warm_tol is None else {"warm_tol": float(warm_tol)}
    arm = {DYNAMIC: {"obstacle_arm": obstacle_arm}} if obstacle_arm != "simple" else {}
    for env_id, ctrl_name, filt, control in tqdm(jobs, desc="safety suite"):
        env = make_filtered_env(env_id, filter_on=filt, control=control,
                                env_kwargs=arm.get(env_id),
                                wrapper_kwargs={"resolution": resolution[env_id], **extra})
        for seed in range(first_seed, first_seed + seeds):
            episodes.append(run_episode(env_id, ctrl_name, filter_on=filt, seed=seed,
                                        control=control, max_steps=max_steps, env=env))
        env.close()
    rows = summarize(e for e in episodes if e.controller != "goal")
    print(f"{'scene':28s} {'control':9s} {'filter':6s} {'episodes':>8s} {'collided':>8s} "
          f"{'rate':>6s} {'fallback':>8s} {'min dist [m]':>12s}")
    for r in rows:
        print(f"{r['env_id']:28s} {r['control']:9s} {r['filter']:6s} {r['episodes']:8d} "
              f"{r['collision_episodes']:8d} {r['collision_rate']:6.1%} {r['fallback_steps']:8d} "
              f"{r['min_distance']:12.4f}")
    goal = summarize(e for e in episodes if e.controller == "goal")
    for r in goal:
        print(f"goal controller {r['control']:9s} filter {r['filter']:3s}: success "
              f"{r['success_rate']:.1%} of {r['episodes']}, collisions {r['collision_episodes']}")
    result = {"adversarial": rows, "goal": goal, "wall_s": time.perf_counter() - start}
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps({**result, "episodes": [e.as_dict() for e in episodes]},
                                        indent=1))
    print(f"{len(episodes)} episodes in {result['wall_s']:.0f} s")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--controls", default="kinematic,dynamic")
    parser.add_argument("--max-steps", type=int, default=300)
    parser.add_argument("--out", default=None)
    parser.add_argument("--first-seed", type=int, default=0,
                        help="seeds first_seed .. first_seed + seeds - 1 (to split a run)")
    parser.add_argument("--obstacle-arm", default="simple", choices=("simple", "ur5e"),
                        help="obstacle arm of the dynamic scene")
    parser.add_argument("--scenes", default="clutter,dynamic")
    parser.add_argument("--filters", default="on,off", help="filter settings to run")
    parser.add_argument("--warm-tol", type=float, default=None,
                        help="warm Poisson tolerance of the wrapper (default: its default)")
    parser.add_argument("--dynamic-resolution", type=float, default=None,
                        help=f"grid cell of the moving scene [m] (default {RESOLUTION[DYNAMIC]})")
    a = parser.parse_args()
    flags = {"on": True, "off": False}
    bad = set(a.filters.split(",")) - set(flags)
    if bad:
        parser.error(f"--filters takes on and/or off, got {sorted(bad)}")
    main(a.seeds, tuple(a.controls.split(",")), a.out, a.max_steps, a.first_seed,
         a.obstacle_arm, tuple(a.scenes.split(",")),
         tuple(flags[f] for f in a.filters.split(",")), a.warm_tol, a.dynamic_resolution)
