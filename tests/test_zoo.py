"""RL Zoo: agents/configs/zoo/ALGO.yml mirror agents/configs/ALGO.json, and rl_zoo3.train /
rl_zoo3.enjoy run them on the registered ids (a few thousand steps each)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

# rl_zoo3 runs only in subprocesses: importing it here would patch Gymnasium's TimeLimit for
# every later test of this worker (rl_zoo3.gym_patches)
if importlib.util.find_spec("rl_zoo3") is None:
    pytest.skip("rl_zoo3 is not installed (the zoo extra)", allow_module_level=True)
yaml = pytest.importorskip("yaml")

import torch.nn as nn  # noqa: E402

from agents.policy import ALGORITHMS  # noqa: E402
from agents.train import _policy_kwargs, resolve_config  # noqa: E402

ROOT = Path(__file__).absolute().parents[1]
ZOO = ROOT / "agents" / "configs" / "zoo"
IDS = ("SliderCrank-v0", "SliderCrankConstantSpeed-v0")
OFF_POLICY = ["learning_starts:100", "batch_size:32", "buffer_size:2000", "train_freq:4", "gradient_steps:1"]
RUNS = [  # (algo, env id, --hyperparams that keep the training tiny)
    ("ppo", "SliderCrank-v0", ["n_envs:2", "n_steps:64", "batch_size:64"]),
    ("ppo", "SliderCrankConstantSpeed-v0", ["n_envs:2", "n_steps:64", "batch_size:64"]),
    ("sac", "SliderCrank-v0", OFF_POLICY),
    ("tqc", "SliderCrankConstantSpeed-v0", [*OFF_POLICY, "policy_kwargs:dict(net_arch=[32,32])"]),
    ("crossq", "SliderCrank-v0", [*OFF_POLICY, "policy_kwargs:dict(net_arch=dict(pi=[32,32],qf=[64,64]))"]),
]


def _zoo_table(algo: str) -> dict:
    return yaml.safe_load((ZOO / f"{algo}.yml").read_text())


def _zoo(module: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}  # one torch thread, as slidercrank train
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_zoo_files_mirror_the_json_configs(algo):
    table = _zoo_table(algo)
    assert set(table) == set(IDS)
    for env_id in IDS:
        entry, cfg = dict(table[env_id]), resolve_config(algo, env_id)
        assert entry.pop("n_envs") == cfg["n_envs"] and entry.pop("n_timesteps") == cfg["total_timesteps"]
        assert eval(entry.pop("normalize")) == cfg["normalize"]
        hyper = dict(cfg["hyperparams"])
        assert eval(entry.pop("policy_kwargs"), {"nn": nn}) == _policy_kwargs(hyper.pop("policy_kwargs"))
        assert entry == hyper


@pytest.mark.parametrize("algo, env_id, tiny", RUNS, ids=[f"{a}-{e}" for a, e, _ in RUNS])
def test_rl_zoo_trains_and_enjoys_with_our_hyperparameters(tmp_path, algo, env_id, tiny):
    logs = tmp_path / "logs"
    common = ["--algo", algo, "--env", env_id, "--gym-packages", "slidercrank_env", "-f", str(logs), "--device", "cpu"]
    trained = _zoo("rl_zoo3.train", *common, "-conf", str(ZOO / f"{algo}.yml"), "-n", "1000", "--seed", "0",
                   "--eval-freq", "-1", "--hyperparams", *tiny)
    assert trained.returncode == 0, trained.stderr[-3000:]
    run = logs / algo / f"{env_id}_1"
    assert (run / f"{env_id}.zip").is_file() and (run / env_id / "vecnormalize.pkl").is_file()
    saved = yaml.load((run / env_id / "config.yml").read_text(), Loader=yaml.UnsafeLoader)  # RL Zoo's own reader
    assert saved["normalize"] == _zoo_table(algo)[env_id]["normalize"]
    enjoyed = _zoo("rl_zoo3.enjoy", *common, "--exp-id", "1", "-n", "600", "--no-render", "--deterministic")
    assert enjoyed.returncode == 0, enjoyed.stderr[-3000:]
    assert "Loading running average" in enjoyed.stdout and "Mean episode length" in enjoyed.stdout
