"""One dataclass per ``psf-gym`` command, parsed with argparse.

Each field carries its help text (and, for options, the valid choices) in its metadata, so
the dataclass is the single place where a command's configuration is defined, cleanrl
style. :func:`add_arguments` turns a dataclass into argparse options and :func:`from_args`
builds the validated dataclass back from the parsed namespace. Validation lives in
``__post_init__``, so configs built in Python are checked exactly like the CLI's.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, get_type_hints

from psf_gym.errors import InvalidParameterError, UnknownOptionError

DEFAULT_ENV = "psf_gym/FR3ReachClutter-v0"
ALGOS = ("ppo", "sac", "td3")
ACTION_SPACES = ("joint", "ee")
TRAIN_FILTERS = ("on", "off", "none")
EVAL_FILTERS = ("on", "off", "both")
VEC_ENVS = ("auto", "dummy", "subproc")
CONTROLLERS = ("goal", "adversarial")
BENCHMARKS = ("core", "poisson", "robot", "filter", "envs", "wrapper")


def _opt(default: Any, help: str, choices: tuple[str, ...] | None = None, **kw: Any) -> Any:
    meta = {"help": help, "choices": choices}
    if isinstance(default, list | dict | tuple):
        return field(default_factory=lambda: default, metadata=meta, **kw)
    return field(default=default, metadata=meta, **kw)


def parse_int_tuple(text: str) -> tuple[int, ...]:
    """Parse ``"64,64"`` into ``(64, 64)``; every entry must be a positive integer."""
    try:
        out = tuple(int(p) for p in text.replace(" ", "").split(",") if p)
    except ValueError as exc:
        raise InvalidParameterError(
            f"expected comma-separated positive integers such as '64,64', got {text!r}"
        ) from exc
    if not out or min(out) <= 0:
        raise InvalidParameterError(f"expected comma-separated positive integers, got {text!r}")
    return out


def _check_choice(what: str, value: str | None, valid: tuple[str, ...]) -> None:
    if value is not None and value not in valid:
        raise UnknownOptionError(what, value, valid)


def _check_positive(**values: float | None) -> None:
    for name, value in values.items():
        if value is not None and not value > 0:
            raise InvalidParameterError(f"{name} must be > 0, got {value}")


@dataclass
class TrainConfig:
    """``psf-gym train``: fit a stable-baselines3 policy with the safety filter on or off."""

    env: str = _opt(DEFAULT_ENV, "Gymnasium env id (a psf_gym/* id for --filter on|off)")
    algo: str = _opt("sac", "RL algorithm", ALGOS)
    filter: str = _opt(
        "on", "on: PSF filter active; off: h logged, actions unfiltered; none: bare env",
        TRAIN_FILTERS,
    )
    timesteps: int = _opt(100_000, "total environment steps")
    n_envs: int = _opt(1, "parallel environments")
    seed: int = _opt(0, "random seed (env i is seeded seed+i)")
    out: str | None = _opt(None, "output folder (default runs/<algo>_<env>_filter-<f>_s<seed>)")
    net_arch: tuple[int, ...] | None = _opt(
        None, "hidden layer sizes, e.g. 64,64 (default: 128,128)"
    )
    learning_rate: float | None = _opt(None, "learning rate (default: per-algorithm)")
    batch_size: int | None = _opt(None, "minibatch size (default: per-algorithm)")
    buffer_size: int | None = _opt(None, "replay buffer size for sac/td3")
    learning_starts: int | None = _opt(None, "random steps before sac/td3 start learning")
    gamma: float | None = _opt(None, "discount factor (default: per-algorithm)")
    n_steps: int | None = _opt(None, "ppo rollout length per env")
    train_freq: int | None = _opt(None, "sac/td3: env steps (per env) between updates (default 1)")
    gradient_steps: int | None = _opt(None, "sac/td3: gradient steps per update (default 1)")
    target_entropy: float | None = _opt(
        None, "sac: entropy target of the automatic temperature [nats] (default -dim(A)); lower "
        "makes the learned mean carry the behaviour rather than the exploration noise"
    )
    her: bool = _opt(
        False, "sac/td3: hindsight experience replay (SB3's HerReplayBuffer, 'future' goals) on "
        "a goal-conditioned dict observation; the env's goal-free action penalty is set to 0 so "
        "relabeled rewards are exact"
    )
    her_goals: int = _opt(4, "--her: relabeled goals per real transition (n_sampled_goal)")
    max_minutes: float | None = _opt(
        None, "wall-clock training budget [min]: stop (and save) once it is spent"
    )
    checkpoint_freq: int = _opt(25_000, "save a checkpoint every this many total steps")
    vec_env: str = _opt("auto", "vectorization (auto: subproc when n_envs > 1)", VEC_ENVS)
    intervention_penalty: float = _opt(0.0, "reward penalty λ‖a_safe − a_nom‖² (filter on)")
    eps: float = _opt(0.1, "surface sampling resolution ε of the filter [m]")
    resolution: float = _opt(0.02, "voxel size of the PSF grid [m]")
    max_episode_steps: int | None = _opt(None, "override the env's time limit [steps]")
    action_space: str = _opt(
        "joint", "policy action: joint velocity, or end-effector velocity (ee; the filter "
        "still filters joint velocities)", ACTION_SPACES,
    )
    control_dt: float | None = _opt(
        None, "control period of the env [s] (default: the env's, 0.01 for the FR3 envs)"
    )
    success_bonus: float | None = _opt(
        None, "reward on reaching the goal (default: the env's, 1.0); with the episode ending "
        "there, a larger bonus makes the last centimetres worth more than hovering outside the "
        "goal tolerance"
    )
    terminate_on_success: bool = _opt(
        True, "end a training episode when the goal is reached (--no-terminate-on-success runs "
        "it to the time limit, so the policy also learns to stay at the goal; evaluation always "
        "ends at the goal)"
    )
    torch_threads: int = _opt(1, "torch intra-op threads (1 is fastest for small nets)")
    device: str = _opt("cpu", "torch device")
    progress_bar: bool = _opt(True, "show a tqdm/rich progress bar")
    verbose: int = _opt(0, "stable-baselines3 verbosity (1 prints its log tables)")

    def __post_init__(self) -> None:
        _check_choice("algo", self.algo, ALGOS)
        _check_choice("filter", self.filter, TRAIN_FILTERS)
        _check_choice("vec_env", self.vec_env, VEC_ENVS)
        _check_choice("action_space", self.action_space, ACTION_SPACES)
        _check_positive(
            timesteps=self.timesteps, n_envs=self.n_envs, learning_rate=self.learning_rate,
            batch_size=self.batch_size, buffer_size=self.buffer_size, gamma=self.gamma,
            n_steps=self.n_steps, train_freq=self.train_freq,
            gradient_steps=self.gradient_steps, max_minutes=self.max_minutes,
            checkpoint_freq=self.checkpoint_freq, eps=self.eps,
            resolution=self.resolution, max_episode_steps=self.max_episode_steps,
            torch_threads=self.torch_threads, control_dt=self.control_dt,
            success_bonus=self.success_bonus,
        )
        if self.target_entropy is not None and (
            self.algo != "sac" or not math.isfinite(self.target_entropy)
        ):
            raise InvalidParameterError(
                f"target_entropy applies to --algo sac and must be finite, got "
                f"{self.target_entropy} with --algo {self.algo}"
            )
        _check_positive(her_goals=self.her_goals)
        if self.her and self.algo == "ppo":
            raise InvalidParameterError("--her needs an off-policy algorithm: --algo sac or td3")
        if self.her and self.intervention_penalty:
            raise InvalidParameterError(
                "--her relabels rewards from goals alone; it needs --intervention-penalty 0, "
                f"got {self.intervention_penalty}")
        if self.learning_starts is not None and self.learning_starts < 0:
            raise InvalidParameterError(f"learning_starts must be >= 0, got {self.learning_starts}")
        if self.intervention_penalty < 0:
            raise InvalidParameterError(
                f"intervention_penalty must be >= 0, got {self.intervention_penalty}"
            )
        if self.net_arch is None:
            # 256-wide SAC critics cost ~3x more per update on a 2-core CPU for little gain
            # on a 71-dim reaching task.
            self.net_arch = (128, 128)
        self.net_arch = tuple(int(n) for n in self.net_arch)
        if not self.net_arch or min(self.net_arch) <= 0:
            raise InvalidParameterError(f"net_arch must be positive sizes, got {self.net_arch}")
        if self.out is None:
            short = self.env.split("/")[-1].split("-")[0].lower()
            self.out = f"runs/{self.algo}_{short}_filter-{self.filter}_s{self.seed}"


@dataclass
class EvaluateConfig:
    """``psf-gym evaluate``: roll out a trained model or a scripted controller."""

    model: str | None = _opt(None, "path of a model.zip written by psf-gym train")
    controller: str | None = _opt(
        None, "scripted controller: goal, adversarial or adversarial:<kind>"
    )
    env: str = _opt(DEFAULT_ENV, "Gymnasium env id")
    filter: str = _opt("both", "evaluate with the filter on, off or both", EVAL_FILTERS)
    episodes: int = _opt(10, "episodes per filter setting (same seeds for each setting)")
    seed: int = _opt(0, "seed of the first episode; episode i uses seed+i")
    out: str = _opt("reports/eval", "output folder for results.json and the plots")
    max_episode_steps: int | None = _opt(None, "override the env's time limit [steps]")
    stochastic: bool = _opt(False, "sample the policy's actions instead of its mode")
    action_space: str = _opt(
        "auto", "policy action space (auto: the model's run config.json, else joint)",
        ("auto", *ACTION_SPACES),
    )
    control_dt: float | None = _opt(
        None, "control period of the env [s] (default: the model's run config.json, else the "
        "env's)"
    )
    eps: float | None = _opt(
        None, "surface sampling resolution ε of the filter [m] (default: the training run's, "
        "else 0.1)"
    )
    resolution: float | None = _opt(
        None, "voxel size of the PSF grid [m] (default: the training run's, else 0.02)"
    )
    plots: bool = _opt(True, "write the PNG plots")
    quiet: bool = _opt(False, "do not print the table")

    def __post_init__(self) -> None:
        if (self.model is None) == (self.controller is None):
            raise InvalidParameterError("give exactly one of --model PATH or --controller NAME")
        if self.controller is not None and self.controller.split(":")[0] not in CONTROLLERS:
            raise UnknownOptionError("controller", self.controller, CONTROLLERS)
        _check_choice("filter", self.filter, EVAL_FILTERS)
        _check_choice("action_space", self.action_space, ("auto", *ACTION_SPACES))
        if self.controller is not None and self.action_space == "ee":
            raise InvalidParameterError("scripted controllers command joint velocities: "
                                        "use --action-space joint or auto with --controller")
        _check_positive(
            episodes=self.episodes, max_episode_steps=self.max_episode_steps, eps=self.eps,
            control_dt=self.control_dt,
            resolution=self.resolution,
        )

    @property
    def modes(self) -> tuple[str, ...]:
        """The filter settings to run, in order."""
        return ("on", "off") if self.filter == "both" else (self.filter,)


@dataclass
class DemoConfig:
    """``psf-gym demo``: scripted controllers, filter on/off, static and dynamic scenes."""

    out: str = _opt("reports/demo", "report folder")
    envs: tuple[str, ...] = _opt((), "comma-separated env ids (default: every psf-gym env)")
    episodes: int = _opt(2, "episodes per scene, controller and filter setting")
    max_episode_steps: int = _opt(300, "episode length [steps] (0.01 s each)")
    seed: int = _opt(0, "seed of the first episode")
    resolution: float = _opt(0.02, "voxel size of the PSF grid [m] (static scenes)")
    dynamic_resolution: float = _opt(
        0.04, "voxel size [m] in scenes with moving obstacles (the PSF is rebuilt every step)"
    )
    gif: bool = _opt(True, "render a short GIF when offscreen rendering works")
    quick: bool = _opt(False, "tiny run for tests: 1 episode of 15 steps, 4 cm voxels, no GIF")

    def __post_init__(self) -> None:
        _check_positive(episodes=self.episodes, max_episode_steps=self.max_episode_steps,
                        resolution=self.resolution)
        self.envs = tuple(self.envs)
        if self.quick:
            self.episodes, self.gif, self.resolution = 1, False, max(self.resolution, 0.04)
            self.dynamic_resolution = max(self.dynamic_resolution, 0.04)
            self.max_episode_steps = min(self.max_episode_steps, 15)


@dataclass
class BenchConfig:
    """``psf-gym bench``: run the benchmarks/*.py scripts and print their tables."""

    only: tuple[str, ...] = _opt((), "comma-separated subset, e.g. core,filter (default: all)")
    dir: str | None = _opt(None, "benchmarks folder (default: the repository's benchmarks/)")
    json: str | None = _opt(None, "also write the figures to this JSON file")
    quick: bool = _opt(False, "pass quick=True to the benchmarks whose main() accepts it")

    def __post_init__(self) -> None:
        self.only = tuple(self.only)
        for name in self.only:
            _check_choice("benchmark", name, BENCHMARKS)


def add_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    """Add one ``--option`` per field of the dataclass ``cls`` to ``parser``.

    Booleans become ``--x/--no-x`` pairs; ``tuple[...]`` fields take a comma-separated list.
    Choices are not enforced by argparse: ``__post_init__`` does it, so the message is the
    same single line whether the config comes from the CLI or from Python.
    """
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        hint = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        help_text = f.metadata.get("help", "")
        choices = f.metadata.get("choices")
        if choices:
            help_text += f" ({'|'.join(choices)})"
        if default not in (None, (), ""):
            shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
            help_text += f" [default: {shown}]"
        if hint is bool:
            parser.add_argument(
                flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default,
                help=help_text,
            )
            continue
        if f.name in ("net_arch",):
            conv = parse_int_tuple
        elif f.name in ("only", "envs"):
            def conv(text: str) -> tuple[str, ...]:
                return tuple(p for p in text.replace(" ", "").split(",") if p)
        else:
            base = hint if hint in (int, float, str) else _optional_base(hint)
            conv = base
        parser.add_argument(flag, dest=f.name, type=conv, default=default, help=help_text)


def _optional_base(hint: Any) -> type:
    args = [a for a in getattr(hint, "__args__", ()) if a is not type(None)]
    return args[0] if args else str


def from_args(cls: type, namespace: argparse.Namespace) -> Any:
    """Build and validate a config dataclass from a parsed namespace."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in vars(namespace).items() if k in names})


def to_dict(config: Any) -> dict[str, Any]:
    """JSON-ready dict of a config (tuples become lists)."""
    return {
        k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()
    }
