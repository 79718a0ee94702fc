"""Resuming a training: after a real SIGKILL, after SIGINT / SIGTERM (which checkpoint first),
off-policy with its replay buffer; a resumed run equals the uninterrupted one bit for bit."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from agents.policy import load_agent  # noqa: E402
from agents.train import train  # noqa: E402
from benchmark.cli import main as cli  # noqa: E402

ROOT = Path(__file__).absolute().parents[1]
CS = "SliderCrankConstantSpeed-v0"
STEPS = 2048
TINY = {"n_envs": 2, "eval": {"freq": 256, "episodes": 1}, "checkpoint_freq": 512,
        "hyperparams": {"n_steps": 64, "batch_size": 64, "n_epochs": 2}}
GRID = list(range(256, STEPS + 1, 256))


@pytest.fixture(scope="module")
def config_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("config") / "tiny.json"
    path.write_text(json.dumps(TINY))
    return path


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, config_file) -> Path:
    return train("ppo", CS, tmp_path_factory.mktemp("reference") / "run", seed=4, timesteps=STEPS,
                 config_file=config_file, quiet=True)


def _args(config_file: Path, out: Path) -> list[str]:
    return ["train", "--algo", "ppo", "--env", CS, "--timesteps", str(STEPS), "--seed", "4", "--config",
            str(config_file), "--out", str(out), "--quiet"]


def _start(config_file: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "benchmark.cli", *_args(config_file, out)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_checkpoint(process: subprocess.Popen, out: Path, timeout: float = 240.0) -> None:
    deadline = time.monotonic() + timeout
    while not any((out / "checkpoints").glob("model_*_steps.zip")):
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, "no checkpoint in time"
        time.sleep(0.05)


def _evaluations(run: Path) -> tuple[list[int], np.ndarray]:
    with np.load(run / "evaluations.npz") as data:
        return data["timesteps"].tolist(), data["results"]


def _parameters(run: Path) -> list[np.ndarray]:
    return [p.detach().numpy().copy() for p in load_agent(run).model.policy.parameters()]


def _assert_equals_uninterrupted(run: Path, reference: Path) -> None:
    steps, results = _evaluations(run)
    assert steps == GRID  # no gap, no duplicate
    np.testing.assert_array_equal(results, _evaluations(reference)[1])
    assert all(np.array_equal(a, b) for a, b in zip(_parameters(run), _parameters(reference)))


def test_killed_run_resumes_to_the_full_budget_and_equals_the_uninterrupted_one(tmp_path, config_file,
                                                                                uninterrupted):
    out = tmp_path / "run"
    process = _start(config_file, out)
    _wait_for_checkpoint(process, out)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=60)
    assert not (out / "meta.json").exists()
    killed_at = max(int(p.name.split("_")[1]) for p in (out / "checkpoints").glob("model_*_steps.zip"))
    assert killed_at < STEPS

    assert cli([*_args(config_file, out), "--resume"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["num_timesteps"] == STEPS and meta["resumed_from_step"] == killed_at
    _assert_equals_uninterrupted(out, uninterrupted)
    agent = load_agent(out)
    env = gym.make(CS)
    obs, _ = env.reset(seed=0)
    assert env.action_space.contains(agent.predict(obs)[0])


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_saves_a_checkpoint_and_exits_with_128_plus_its_number(tmp_path, config_file, uninterrupted,
                                                                        signum):
    out = tmp_path / "run"
    process = _start(config_file, out)
    _wait_for_checkpoint(process, out)
    process.send_signal(signum)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 128 + signum
    assert "Traceback" not in stderr and f"interrupted ({signal.Signals(signum).name} at step" in stderr
    stopped_at = int(stderr.split(" at step ")[1].split(")")[0])
    assert (out / "checkpoints" / f"model_{stopped_at}_steps.zip").is_file()
    assert (out / "checkpoints" / f"model_envs_{stopped_at}_steps.pkl").is_file()
    assert cli([*_args(config_file, out), "--resume"]) == 0
    assert json.loads((out / "meta.json").read_text())["resumed_from_step"] == stopped_at
    _assert_equals_uninterrupted(out, uninterrupted)


def test_resume_of_a_finished_run_or_with_another_config(tmp_path, config_file, uninterrupted, capsys):
    out = tmp_path / "run"
    shutil.copytree(uninterrupted, out)
    stamp = (out / "model.zip").stat().st_mtime_ns
    assert cli([*_args(config_file, out), "--resume"]) == 0
    assert "is finished" in capsys.readouterr().out
    assert (out / "model.zip").stat().st_mtime_ns == stamp

    other = tmp_path / "other.json"
    other.write_text(json.dumps({**TINY, "hyperparams": {**TINY["hyperparams"], "n_epochs": 3}}))
    args = _args(other, out)
    args[args.index("--timesteps") + 1] = "4096"
    assert cli([*args, "--resume"]) == 2
    err = capsys.readouterr().err
    assert "differing keys: hyperparams.n_epochs, total_timesteps" in err and str(out / "config.json") in err
    assert cli([*_args(config_file, tmp_path / "none"), "--resume"]) == 2
    assert "no config.json" in capsys.readouterr().err


@pytest.mark.parametrize("algo", ["sac", "tqc"])
def test_off_policy_resume_restores_the_replay_buffer(tmp_path, algo):
    tiny = {"eval": {"freq": 150, "episodes": 1}, "checkpoint_freq": 150,
            "hyperparams": {"learning_starts": 100, "batch_size": 32, "buffer_size": 1000, "train_freq": 4,
                            "gradient_steps": 1, "use_sde": True, "policy_kwargs": {"net_arch": [32, 32]}}}
    reference = train(algo, CS, tmp_path / "reference", seed=2, timesteps=600, overrides=tiny, quiet=True)
    buffers = sorted(p.name for p in (reference / "checkpoints").glob("model_replay_buffer_*"))
    assert buffers == ["model_replay_buffer_452_steps.pkl"]  # only the latest one is kept
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    for name in ("meta.json", "model.zip"):  # as if killed after the checkpoint at step 452
        (out / name).unlink()
    train(algo, CS, out, seed=2, timesteps=600, overrides=tiny, quiet=True, resume=True)
    assert json.loads((out / "meta.json").read_text())["resumed_from_step"] == 452
    assert _evaluations(out)[0] == [150, 300, 450, 600]
    np.testing.assert_array_equal(_evaluations(out)[1], _evaluations(reference)[1])
    assert all(np.array_equal(a, b) for a, b in zip(_parameters(out), _parameters(reference)))


def test_tensorboard_events_hold_eval_returns_and_steps_per_second(uninterrupted):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(uninterrupted / "tb"))
    events.Reload()
    tags = events.Tags()["scalars"]
    assert {"eval/mean_reward", "time/steps_per_s", "train/loss"} <= set(tags)
    assert [e.step for e in events.Scalars("eval/mean_reward")] == GRID
    assert all(e.value > 0 for e in events.Scalars("time/steps_per_s"))


@pytest.mark.parametrize("vec_env, residual, time_feature",
                         [("dummy", None, False), ("native", {"base": "pi-dvf"}, False), ("dummy", {"base": "fl"}, False),
                          ("native", None, True)],
                         ids=["dummy", "native-residual", "dummy-residual", "native-time-feature"])
def test_resume_is_exact_for_gym_envs_and_residual_agents(tmp_path, vec_env, residual, time_feature):
    tiny = {**TINY, "vec_env": vec_env, "checkpoint_freq": 256, "time_feature": time_feature}
    kwargs = {"seed": 1, "timesteps": 1024, "overrides": tiny, "residual": residual, "quiet": True}
    reference = train("ppo", "SliderCrank-v0", tmp_path / "reference", **kwargs)
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    for path in [out / "meta.json", out / "model.zip", *(out / "checkpoints").glob("model_*768_steps.*")]:
        path.unlink()  # as if killed after the checkpoint at step 512
    train("ppo", "SliderCrank-v0", out, resume=True, **kwargs)
    assert json.loads((out / "meta.json").read_text())["resumed_from_step"] == 512
    np.testing.assert_array_equal(_evaluations(out)[1], _evaluations(reference)[1])
    policy = (lambda run: load_agent(run).agent) if residual or time_feature else load_agent
    ours, theirs = (policy(run).model.policy.parameters() for run in (out, reference))
    assert all(np.array_equal(a.detach().numpy(), b.detach().numpy()) for a, b in zip(ours, theirs))
