"""Config validation before any env is built: exit status 2 and one line naming the file,
the dotted key and the valid keys; no traceback for a user's mistake."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

import agents.train as T  # noqa: E402
from benchmark.cli import main as cli  # noqa: E402

ROOT = Path(__file__).absolute().parents[1]


@pytest.fixture
def no_envs(monkeypatch):
    """Fails the test if an env is built."""
    def refuse(*args, **kwargs):
        raise AssertionError("an env was built before the config was checked")

    monkeypatch.setattr(T, "make_envs", refuse)


def _error(tmp_path, capsys, data, algo="ppo", text=None) -> str:
    path = tmp_path / "config.json"
    path.write_text(text if text is not None else json.dumps(data))
    rc = cli(["train", "--algo", algo, "--config", str(path), "--out", str(tmp_path / "run"), "--quiet"])
    captured = capsys.readouterr()
    assert rc == 2 and captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"slidercrank train: error: {path}: ")
    assert not (tmp_path / "run").exists()
    return lines[0]


@pytest.mark.parametrize("algo, data, key, valid", [
    ("ppo", {"n_env": 4}, "n_env", "n_envs, vec_env"),
    ("ppo", {"hyperparams": {"learning_rat": 1e-3}}, "hyperparams.learning_rat", "learning_rate, n_steps"),
    ("sac", {"hyperparams": {"n_epochs": 3}}, "hyperparams.n_epochs", "learning_rate, buffer_size"),
    ("crossq", {"hyperparams": {"tau": 0.01}}, "hyperparams.tau", "policy_delay"),
    ("tqc", {"hyperparams": {"policy_kwargs": {"n_quantile": 5}}}, "hyperparams.policy_kwargs.n_quantile",
     "n_quantiles, n_critics"),
    ("ppo", {"hyperparams": {"policy_kwargs": {"log_std": -2}}}, "hyperparams.policy_kwargs.log_std", "log_std_init"),
    ("ppo", {"normalize": {"norm_obz": True}}, "normalize.norm_obz", "norm_obs, norm_reward"),
    ("ppo", {"eval": {"frequency": 10}}, "eval.frequency", "freq, episodes"),
    ("ppo", {"env_kwargs": {"obs_nois": 0.1}}, "env_kwargs.obs_nois", "obs_noise"),
    ("ppo", {"env_kwargs": {"params": {"EJ": 1.0}}}, "env_kwargs.params.EJ", "EI"),
    ("ppo", {"residual": {"base": "fl", "scal": 1}}, "residual.scal", "base, scale"),
    ("ppo", {"default": {"hyperparams": {"gama": 0.9}}}, "default.hyperparams.gama", "gamma"),
    ("ppo", {"SliderCrank-v0": {"n_envs": 2}, "CartPole-v1": {}}, "CartPole-v1", "default, SliderCrank-v0"),
])
def test_unknown_key_at_any_level_names_file_dotted_key_and_valid_keys(tmp_path, capsys, no_envs, algo, data, key,
                                                                       valid):
    line = _error(tmp_path, capsys, data, algo)
    assert f"unknown key '{key}'; valid keys: " in line and valid in line


@pytest.mark.parametrize("data, match", [
    ({"n_envs": 0}, "n_envs must be a positive integer, got 0"),
    ({"eval": {"episodes": 1.5}}, "eval.episodes must be a positive integer, got 1.5"),
    ({"vec_env": "ray"}, "vec_env must be one of ['native', 'dummy', 'subproc'], got 'ray'"),
    ({"hyperparams": {"policy": "TransformerPolicy"}}, "hyperparams.policy must be one of"),
    ({"hyperparams": {"policy_kwargs": {"activation_fn": "os.system"}}}, "policy_kwargs.activation_fn must be"),
    ({"env_kwargs": {"obs_noise": -1}}, "env_kwargs: obs_noise must be"),
    ({"env_kwargs": {"randomize": {"EX": [0.9, 1.1]}}}, "env_kwargs: randomize: 'EX'"),
    ({"residual": {"base": "optimum"}}, "residual: the baseline 'optimum' does not apply"),
    ({"hyperparams": []}, "hyperparams must be a JSON object"),
    ({"hyperparams": {"learning_rate": "cos_1e-3"}}, "hyperparams.learning_rate: a schedule is 'lin_X'"),
    ({"hyperparams": {"clip_range": "lin_-0.2"}}, "hyperparams.clip_range: a schedule is 'lin_X'"),
    ({"hyperparams": {"learning_rate": "lin_nan"}}, "hyperparams.learning_rate: a schedule is 'lin_X'"),
])
def test_invalid_values_name_the_parameter(tmp_path, capsys, no_envs, data, match):
    assert match in _error(tmp_path, capsys, data)


def test_invalid_json_names_file_line_and_column(tmp_path, capsys, no_envs):
    line = _error(tmp_path, capsys, None, text='{"n_envs": 4,\n  "eval": {"freq": 10,}\n}\n')
    assert "invalid JSON at line 2, column 23" in line


def test_a_missing_config_file(tmp_path, capsys, no_envs):
    assert cli(["train", "--algo", "sac", "--config", str(tmp_path / "none.json")]) == 2
    assert f"{tmp_path / 'none.json'}: no such file" in capsys.readouterr().err


def test_the_command_line_exits_2_without_a_traceback(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"hyperparams": {"learning_rat": 1e-3}}))
    done = subprocess.run([sys.executable, "-m", "benchmark.cli", "train", "--algo", "ppo", "--config", str(path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert f"{path}: unknown key 'hyperparams.learning_rat'; valid keys: policy, learning_rate" in done.stderr


def test_the_python_api_raises_type_error_for_an_unknown_argument(tmp_path):
    with pytest.raises(TypeError, match="unexpected keyword argument 'timestep'"):
        T.train("ppo", "SliderCrank-v0", tmp_path, timestep=10)


def test_a_linear_schedule_decays_to_zero_over_the_run(tmp_path):
    data = {"n_envs": 4, "total_timesteps": 64, "eval": {"freq": 1000, "episodes": 1},
            "hyperparams": {"n_steps": 16, "batch_size": 32, "n_epochs": 1, "learning_rate": "lin_1e-3",
                            "clip_range": "lin_0.2"}}
    path = tmp_path / "config.json"
    path.write_text(json.dumps(data))
    T.train("ppo", "SliderCrank-v0", tmp_path / "run", config_file=path, quiet=True)
    from stable_baselines3 import PPO

    model = PPO.load(tmp_path / "run" / "model.zip", device="cpu")
    assert model.lr_schedule(1.0) == pytest.approx(1e-3) and model.lr_schedule(0.25) == pytest.approx(2.5e-4)
    assert model.clip_range(0.5) == pytest.approx(0.1)
    assert model.policy.optimizer.param_groups[0]["lr"] < 1e-3
    assert json.loads((tmp_path / "run" / "config.json").read_text())["hyperparams"]["learning_rate"] == "lin_1e-3"


def test_repeated_config_files_merge_in_their_order(tmp_path, capsys, no_envs):
    configs = ROOT / "agents" / "configs"
    both = T.resolve_config("ppo", "SliderCrank-v0", [configs / "residual_pi-dvf.json", configs / "generalist.json"])
    residual = T.resolve_config("ppo", "SliderCrank-v0", configs / "residual_pi-dvf.json")
    assert T.differing_keys(residual, both) == ["env_kwargs.omega_ref_range"]
    assert both["env_kwargs"]["omega_ref_range"] == [0.1, 0.45] and both["residual"]["base"] == "pi-dvf"
    on_pi = T.resolve_config("ppo", "SliderCrank-v0", [configs / "residual_pi-dvf.json", configs / "residual_pi.json"])
    assert T.differing_keys(residual, on_pi) == ["residual.base_options.added_damping"]  # PPO's recipe, the PI's base
    assert on_pi["residual"]["base_options"]["added_damping"] == 0.0
    first, second = tmp_path / "first.json", tmp_path / "second.json"
    first.write_text(json.dumps({"total_timesteps": 1000, "n_envs": 4}))
    second.write_text(json.dumps({"total_timesteps": 2000}))
    merged = T.resolve_config("ppo", "SliderCrank-v0", [first, second])
    assert (merged["total_timesteps"], merged["n_envs"]) == (2000, 4)
    assert T.resolve_config("ppo", "SliderCrank-v0", [second, first])["total_timesteps"] == 1000
    second.write_text(json.dumps({"n_env": 8}))
    rc = cli(["train", "--algo", "ppo", "--config", str(first), "--config", str(second), "--out",
              str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and f"{second}: unknown key 'n_env'" in err  # the file that holds the typo
