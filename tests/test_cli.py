"""Tests of the ``psf-gym`` command line: exit codes, one-line errors, console script."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from psf_gym.agents.cli import main


def run_main(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(err: str, *fragments: str) -> None:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("error:") and "Traceback" not in err
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])


def test_help_exits_zero(capsys):
    code, out, _ = run_main(capsys, "--help")
    assert code == 0 and "train" in out and "evaluate" in out and "bench" in out
    code, out, _ = run_main(capsys, "train", "--help")
    assert code == 0 and "--net-arch" in out and "--filter" in out


def test_no_command_is_a_usage_error(capsys):
    code, _, err = run_main(capsys)
    assert code == 2 and "COMMAND" in err


def test_unknown_algorithm(capsys):
    code, _, err = run_main(capsys, "train", "--algo", "dqn")
    assert code == 2
    assert_one_line_error(err, "unknown algo 'dqn'", "'ppo', 'sac', 'td3'")


def test_unknown_env_id(capsys):
    code, _, err = run_main(capsys, "train", "--env", "psf_gym/NoSuch-v0", "--timesteps", "10")
    assert code == 1
    assert_one_line_error(err, "unknown env id 'psf_gym/NoSuch-v0'")


def test_bad_option_value_and_unknown_option(capsys):
    code, _, err = run_main(capsys, "train", "--timesteps", "many")
    assert code == 2
    assert_one_line_error(err, "--timesteps", "invalid int value")
    code, _, err = run_main(capsys, "evaluate", "--controller", "goal", "--frobnicate")
    assert code == 2
    assert_one_line_error(err, "unrecognized arguments: --frobnicate")
    code, _, err = run_main(capsys, "train", "--net-arch", "64,x")
    assert code == 2
    assert_one_line_error(err, "--net-arch")


def test_evaluate_needs_a_policy(capsys):
    code, _, err = run_main(capsys, "evaluate")
    assert code == 2
    assert_one_line_error(err, "exactly one of --model PATH or --controller NAME")


def test_missing_model_file(capsys, tmp_path):
    missing = tmp_path / "nope.zip"
    code, _, err = run_main(capsys, "evaluate", "--model", str(missing), "--episodes", "1")
    assert code == 1
    assert_one_line_error(err, "model file not found", "nope.zip")


def test_corrupt_model_file(capsys, tmp_path):
    bad = tmp_path / "model.zip"
    bad.write_text("garbage")
    code, _, err = run_main(capsys, "evaluate", "--model", str(bad), "--episodes", "1")
    assert code == 1
    assert_one_line_error(err, "not a stable-baselines3 model")


def test_model_trained_on_another_env_is_rejected(capsys, tmp_path):
    out = tmp_path / "pend"
    code, _, _ = run_main(capsys, "train", "--env", "Pendulum-v1", "--filter", "none",
                          "--algo", "ppo", "--timesteps", "128", "--net-arch", "8",
                          "--no-progress-bar", "--out", str(out))
    assert code == 0 and (out / "model.zip").is_file() and (out / "config.json").is_file()
    code, _, err = run_main(capsys, "evaluate", "--model", str(out / "model.zip"),
                            "--episodes", "1", "--filter", "on", "--out", str(tmp_path / "e"))
    assert code == 1
    assert_one_line_error(err, "does not match the env", "observation_space")


def test_bench_unknown_name(capsys):
    code, _, err = run_main(capsys, "bench", "--only", "core,warp")
    assert code == 2
    assert_one_line_error(err, "unknown benchmark 'warp'")


def test_console_script_in_a_subprocess():
    exe = shutil.which("psf-gym")
    cmd = [exe] if exe else [sys.executable, "-m", "psf_gym"]
    proc = subprocess.run([*cmd, "train", "--algo", "a2c"], capture_output=True, text=True,
                          timeout=120, env=dict(os.environ, PYTHONWARNINGS="ignore"))
    assert proc.returncode == 2
    assert_one_line_error(proc.stderr, "unknown algo 'a2c'")
    proc = subprocess.run([sys.executable, "-m", "psf_gym", "--help"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0 and "psf-gym" in proc.stdout


@pytest.mark.parametrize("argv", [["demo", "--episodes", "0"], ["evaluate", "--controller",
                                                                "goal", "--episodes", "-1"]])
def test_nonpositive_counts(capsys, argv):
    code, _, err = run_main(capsys, *argv)
    assert code == 2
    assert_one_line_error(err, "must be > 0")


def _have_envs() -> bool:
    try:
        import psf_gym.envs
        import psf_gym.wrappers  # noqa: F401
    except ImportError:
        return False
    return True


needs_envs = pytest.mark.skipif(not _have_envs(), reason="psf_gym.envs not available")


@needs_envs
def test_train_then_evaluate_model_via_cli(capsys, tmp_path):
    import json

    run = tmp_path / "run"
    code, out, err = run_main(capsys, "train", "--algo", "ppo", "--filter", "on", "--timesteps",
                              "64", "--n-steps", "64", "--net-arch", "16", "--max-episode-steps",
                              "50", "--no-progress-bar", "--out", str(run))
    assert code == 0, err
    assert "model:" in out and (run / "model.zip").is_file()
    ev = tmp_path / "eval"
    code, out, err = run_main(capsys, "evaluate", "--model", str(run / "model.zip"), "--episodes",
                              "1", "--max-episode-steps", "20", "--out", str(ev), "--no-plots")
    assert code == 0, err
    data = json.loads((ev / "results.json").read_text())
    assert data["policy"] == f"model:{run / 'model.zip'}" and data["plots"] == []
    assert data["summary"]["on"]["steps"] == 20 and data["summary"]["off"]["steps"] == 20
    assert "success" in out and "FR3ReachClutter-v0" in out  # the rich table


@needs_envs
def test_demo_quick_writes_report(capsys, tmp_path):
    code, out, err = run_main(capsys, "demo", "--quick", "--out", str(tmp_path))
    assert code == 0, err
    report = (tmp_path / "report.md").read_text()
    assert report.count("| on |") >= 4 and report.count("| off |") >= 4
    assert "FR3ReachDynamic-v0" in report and "No GIF" in report
    linked = [ln[ln.index("(") + 1:-1] for ln in report.splitlines() if ln.startswith("![")]
    assert len(linked) >= 16
    for rel in linked:
        assert (tmp_path / rel).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "psf-gym demo" in out


def test_demo_unknown_env(capsys):
    code, _, err = run_main(capsys, "demo", "--quick", "--envs", "psf_gym/Nope-v0")
    assert code == 1
    assert_one_line_error(err, "unknown env id 'psf_gym/Nope-v0'", "FR3ReachClutter-v0")
