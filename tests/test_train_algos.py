"""The algorithm registry: TQC and CrossQ (sb3-contrib) train through the one train path,
and their runs load back through agents.policy.load_agent and act."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("sb3_contrib")

import slidercrank_env  # noqa: E402, F401
from agents.policy import ALGORITHMS, algorithm_class, load_agent  # noqa: E402
from agents.train import CONFIG_DIR, resolve_config  # noqa: E402
from benchmark.cli import main as cli  # noqa: E402
from slidercrank_env import evaluation as E  # noqa: E402

TINY = {"eval": {"freq": 500, "episodes": 1}, "checkpoint_freq": 500,
        "hyperparams": {"learning_starts": 200, "batch_size": 32, "buffer_size": 2000, "train_freq": 4,
                        "gradient_steps": 1}}
TINY_NETS = {"tqc": {"net_arch": [32, 32]}, "crossq": {"net_arch": {"pi": [32, 32], "qf": [64, 64]}}}


def test_every_registered_algorithm_has_a_config_of_the_same_shape():
    sac = json.loads((CONFIG_DIR / "sac.json").read_text())
    for name in ALGORITHMS:
        table = json.loads((CONFIG_DIR / f"{name}.json").read_text())
        assert set(table) == set(sac) and set(table["default"]) == set(sac["default"]), name
        assert resolve_config(name, "SliderCrank-v0")["algo"] == name
    assert algorithm_class("tqc").__name__ == "TQC" and algorithm_class("crossq").__name__ == "CrossQ"
    with pytest.raises(ValueError, match=r"algo must be one of \['ppo', 'sac', 'tqc', 'crossq'\], got 'dqn'"):
        algorithm_class("dqn")


def test_crossq_config_has_no_target_network_and_uses_batch_renorm():
    hyper = resolve_config("crossq", "SliderCrank-v0")["hyperparams"]
    assert "tau" not in hyper and hyper["policy_delay"] == 3
    assert hyper["policy_kwargs"]["renorm_warmup_steps"] == 10_000


@pytest.mark.parametrize("algo", ["tqc", "crossq"])
def test_tiny_training_loads_back_and_acts(tmp_path, algo):
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps({**TINY, "hyperparams": {**TINY["hyperparams"], "policy_kwargs": TINY_NETS[algo]}}))
    out = tmp_path / algo
    rc = cli(["train", "--algo", algo, "--env", "SliderCrank-v0", "--timesteps", "1000", "--config", str(cfg),
              "--out", str(out), "--quiet"])
    assert rc == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["algo"] == algo and meta["num_timesteps"] == 1000
    assert any((out / "checkpoints").glob("model_replay_buffer_*_steps.pkl"))
    agent = load_agent(out)
    assert type(agent.model) is algorithm_class(algo)
    env = gym.make("SliderCrank-v0")
    obs, _ = env.reset(seed=0)
    action, _ = agent.predict(obs)
    assert env.action_space.contains(action)
    evaluation = E.evaluate(agent, "SliderCrank-v0", n_episodes=1)
    assert np.isfinite(evaluation.metrics[0]["rms_w_mm"])
