"""RL agents: tiny trainings through the CLI, seed determinism, and the shipped agents."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from agents.policy import load_agent, shipped_agents, shipped_run  # noqa: E402
from agents.train import resolve_config  # noqa: E402
from benchmark.cli import main as cli  # noqa: E402
from slidercrank_env import evaluation as E  # noqa: E402

TINY = {
    "ppo": {"n_envs": 2, "eval": {"freq": 128, "episodes": 1}, "checkpoint_freq": 128,
            "hyperparams": {"n_steps": 64, "batch_size": 64, "n_epochs": 2}},
    "sac": {"eval": {"freq": 150, "episodes": 1}, "checkpoint_freq": 150,
            "hyperparams": {"learning_starts": 100, "batch_size": 32, "buffer_size": 1000,
                            "train_freq": 4, "gradient_steps": 1}},
}
STEPS = {"ppo": 256, "sac": 300}


def _train(tmp_path: Path, algo: str, env: str, name: str) -> Path:
    cfg = tmp_path / f"{algo}_tiny.json"
    cfg.write_text(json.dumps(TINY[algo]))
    out = tmp_path / name
    rc = cli(["train", "--algo", algo, "--env", env, "--timesteps", str(STEPS[algo]), "--seed", "3",
              "--config", str(cfg), "--out", str(out), "--quiet"])
    assert rc == 0
    return out


def _parameters(run_dir: Path) -> list[np.ndarray]:
    agent = load_agent(run_dir)
    return [p.detach().numpy().copy() for p in agent.model.policy.parameters()]


@pytest.mark.parametrize("algo, env", [("ppo", "SliderCrankConstantSpeed-v0"), ("sac", "SliderCrank-v0")])
def test_tiny_training_through_cli_writes_a_complete_run(tmp_path, algo, env):
    run_dir = _train(tmp_path, algo, env, "run")
    for name in ("model.zip", "vecnormalize.pkl", "meta.json", "config.json", "command.txt",
                 "evaluations.npz", "learning_curve.csv", "learning_curve.png"):
        assert (run_dir / name).is_file(), name
    assert any((run_dir / "checkpoints").glob("model_*_steps.zip"))
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["algo"] == algo and meta["seed"] == 3 and meta["env_id"].endswith(env)
    assert meta["total_timesteps"] == STEPS[algo] and meta["git_commit"]
    config = json.loads((run_dir / "config.json").read_text())
    assert config["total_timesteps"] == STEPS[algo]
    assert config["hyperparams"]["batch_size"] == TINY[algo]["hyperparams"]["batch_size"]
    rows = (run_dir / "learning_curve.csv").read_text().strip().splitlines()
    assert rows[0] == "timesteps,mean_return,std_return" and len(rows) >= 2
    agent = load_agent(run_dir)
    evaluation = E.evaluate(agent, env, n_episodes=1)
    assert evaluation.metrics[0]["rms_w_mm"] > 0


def test_training_twice_with_one_seed_is_identical(tmp_path):
    first = _parameters(_train(tmp_path, "ppo", "SliderCrankConstantSpeed-v0", "a"))
    second = _parameters(_train(tmp_path, "ppo", "SliderCrankConstantSpeed-v0", "b"))
    assert len(first) == len(second) > 0
    assert all(np.array_equal(x, y) for x, y in zip(first, second))
    assert load_agent(tmp_path / "a").model.num_timesteps == STEPS["ppo"]


def test_config_rejects_unknown_keys_and_activations(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"learning_rat": 1e-3}))
    with pytest.raises(ValueError, match="learning_rat"):
        resolve_config("ppo", "SliderCrank-v0", bad)
    bad.write_text(json.dumps({"hyperparams": {"policy_kwargs": {"activation_fn": "os.system"}}}))
    with pytest.raises(ValueError, match="activation_fn"):
        resolve_config("ppo", "SliderCrank-v0", bad)
    with pytest.raises(ValueError, match="algo"):
        resolve_config("dqn", "SliderCrank-v0")


SHIPPED = shipped_agents()


def test_agents_are_shipped_for_both_envs_and_algorithms():
    """PPO on both tasks, SAC at constant speed (SAC on SliderCrank-v0 is retired: docs/training.md)."""
    metas = [json.loads((shipped_run(p) / "meta.json").read_text()) for p in SHIPPED]
    found = {(m["algo"], m["env_id"].split(":")[-1]) for m in metas}
    assert found >= {("ppo", "SliderCrank-v0"), ("ppo", "SliderCrankConstantSpeed-v0"),
                     ("sac", "SliderCrankConstantSpeed-v0")}


@pytest.mark.parametrize("folder", SHIPPED, ids=[p.name for p in SHIPPED])
def test_shipped_agent_beats_the_open_loop(folder):
    import baselines

    agent = load_agent(folder)
    env_id = agent.env_id.split(":")[-1]
    seeds = E.default_seeds(2)
    trained = E.evaluate(agent, env_id, agent.env_kwargs, seeds=seeds)
    floor = E.evaluate(baselines.make("open-loop", env_id, agent.env_kwargs), env_id, agent.env_kwargs, seeds=seeds)
    mean = lambda ev, key: ev.summary()[key]["mean"]  # noqa: E731
    assert mean(trained, "failed") <= mean(floor, "failed")  # a speed range reaches where the rod fails anyway
    assert mean(trained, "return") > mean(floor, "return")
    if env_id == "SliderCrankConstantSpeed-v0":  # on the free crank the open loop's RMS is bought with ~30 % speed error
        assert mean(trained, "rms_w_mm") < mean(floor, "rms_w_mm")
    else:
        assert mean(trained, "speed_err_pct") < mean(floor, "speed_err_pct")


def test_a_channel_constant_in_training_is_held_at_its_training_value():
    from types import SimpleNamespace

    from stable_baselines3.common.running_mean_std import RunningMeanStd

    from agents.policy import NormalizedPolicy

    rng = np.random.default_rng(0)
    batch = np.column_stack([rng.normal(0, 1, 5000), np.full(5000, 0.4), rng.normal(0, 1e-2, 5000)])
    stats = RunningMeanStd(shape=(3,))
    stats.update(batch)
    vecnorm = SimpleNamespace(norm_obs=True, clip_obs=10.0, epsilon=1e-8, obs_rms=stats)
    policy = NormalizedPolicy.from_vec_normalize(None, vecnorm, {})
    assert policy.held.tolist() == [False, True, False]
    noisy = batch[:3] + np.array([0.0, 1e-3, 0.0])
    np.testing.assert_array_equal(policy.normalize(noisy)[:, 1], 0.0)
    np.testing.assert_array_equal(policy.normalize(noisy)[:, [0, 2]], policy.normalize(batch[:3])[:, [0, 2]])
    assert np.abs(policy.normalize(batch[:3])[:, 2]).max() > 1e-2  # a small but varying channel is not held


def test_encoder_noise_on_the_prescribed_speed_does_not_derail_the_constant_speed_sac():
    """At a prescribed speed the encoder channel never moves in training; its noise must not reach
    the network at VecNormalize's 1e4 gain."""
    agent = load_agent(Path(__file__).parents[1] / "agents" / "trained" / "sac_constant_speed")
    seeds = E.default_seeds(2)
    clean = E.evaluate(agent, agent.env_id, {}, seeds=seeds).summary()["return"]["mean"]
    noisy = E.evaluate(agent, agent.env_id, {"obs_noise": 0.005}, seeds=seeds).summary()["return"]["mean"]
    assert noisy > 1.05 * clean  # returns are negative: at most 5 % worse
