"""A short GIF of a scripted controller, rendered offscreen in a child process.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when it is first imported, and a broken
GL stack can abort the process, so :func:`render_gif_isolated` runs :func:`render_gif` in a
fresh interpreter (``python -m psf_gym.agents.gif``), trying ``$MUJOCO_GL`` or else ``egl``
then ``osmesa`` (Debian: ``libosmesa6``). It returns None and a note when none works.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np


def render_gif(
    env_id: str, controller: str, filter: str, path: Path, *, seed: int = 0, steps: int = 150,
    every: int = 3, fps: int = 20, downscale: int = 2,
) -> Path:
    """Render one episode (``steps`` steps, every ``every``-th frame) to a looping GIF.

    Needs a working offscreen GL backend in this process (``MUJOCO_GL`` set before MuJoCo
    is imported).
    """
    import imageio.v3 as iio

    from psf_gym.agents.make_env import make_env
    from psf_gym.controllers import make_controller

    env = make_env(env_id, filter=filter, max_episode_steps=steps, render_mode="rgb_array",
                   monitor=False)
    try:
        policy = make_controller(controller)
        obs, _ = env.reset(seed=seed)
        policy.reset(env.unwrapped, np.random.default_rng(seed))
        frames = [env.render()[::downscale, ::downscale]]
        for k in range(steps):
            obs, _, terminated, truncated, _ = env.step(policy(obs, env.unwrapped))
            if k % every == 0:
                frames.append(env.render()[::downscale, ::downscale])
            if terminated or truncated:
                break
    finally:
        env.close()
    path = Path(path)
    iio.imwrite(path, np.stack(frames), duration=1000 / fps, loop=0)
    return path


def render_gif_isolated(
    env_id: str, controller: str, filter: str, path: Path, *, seed: int = 0, steps: int = 150,
    timeout: float = 240.0,
) -> tuple[Path | None, str]:
    """Try :func:`render_gif` in a child process per GL backend.

    Returns:
        ``(path, backend)`` on success, or ``(None, note)`` saying why no GIF was written.
    """
    backends = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else ["egl", "osmesa"]
    errors = []
    for backend in backends:
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        cmd = [sys.executable, "-m", "psf_gym.agents.gif", env_id, controller, filter,
               str(path), "--seed", str(seed), "--steps", str(steps)]
        try:
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            errors.append(f"{backend}: timed out after {timeout:.0f} s")
            continue
        if proc.returncode == 0 and Path(path).is_file():
            return Path(path), backend
        last = (proc.stderr.strip().splitlines() or [f"exit code {proc.returncode}"])[-1]
        errors.append(f"{backend}: {last}")
    return None, "offscreen rendering unavailable (" + "; ".join(errors) + ")"


def _main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m psf_gym.agents.gif", description=__doc__)
    p.add_argument("env_id")
    p.add_argument("controller")
    p.add_argument("filter", choices=("on", "off"))
    p.add_argument("path", type=Path)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=150)
    a = p.parse_args(argv)
    render_gif(a.env_id, a.controller, a.filter, a.path, seed=a.seed, steps=a.steps)
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
