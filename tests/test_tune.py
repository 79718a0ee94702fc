"""``slidercrank tune``: spec validation, a tiny real study on local Ray (Optuna TPE + ASHA),
--resume of a finished study, the tuning seeds kept off the evaluation seeds."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from benchmark.tune import EVALUATION_SEEDS, TuneSpec, check_disjoint, trial_curve, tuning_seeds

CONFIGS = Path(__file__).resolve().parents[1] / "agents" / "configs" / "tune"
pytestmark = pytest.mark.xdist_group("ray")  # one worker: no two local Ray instances at once

#: a tiny study: 3 trials of 512 PPO steps (4 envs), a tuning evaluation every 128 steps, ASHA at 128 and 256
TINY = {
    "name": "tiny",
    "algo": "ppo",
    "task": "SliderCrankConstantSpeed-v0",
    "config": {"n_envs": 4, "eval": {"freq": 512, "episodes": 1}, "checkpoint_freq": 256,
               "hyperparams": {"n_steps": 32, "batch_size": 64, "n_epochs": 1}},
    "search": {"hyperparams.learning_rate": {"loguniform": [1e-4, 3e-3]},
               "hyperparams.policy_kwargs.log_std_init": {"uniform": [-4, -1]},
               "hyperparams.policy_kwargs.net_arch": {"choice": [{"pi": [16], "vf": [16]}, {"pi": [32], "vf": [32]}]}},
    "num_samples": 3,
    "total_timesteps": 512,
    "eval_interval": 128,
    "asha": {"grace_period": 128, "reduction_factor": 2},
    "tuning_episodes": 1,
}


def _write(tmp_path: Path, data: dict, name: str = "spec.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """The tiny study through the CLI, which starts (and stops) its own local Ray."""
    pytest.importorskip("ray")
    pytest.importorskip("optuna")
    pytest.importorskip("stable_baselines3")
    from benchmark.cli import main as cli

    folder = tmp_path_factory.mktemp("tune")
    spec = _write(folder, TINY, "tiny.json")
    out = folder / "out"
    assert cli(["tune", str(spec), "--out", str(out)]) == 0
    return spec, out


def test_a_tiny_study_writes_trials_and_a_best_config(study, capsys):
    import ray

    from agents.train import resolve_config

    spec_path, out = study
    assert not ray.is_initialized()
    with open(out / "trials.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3
    assert set(TINY["search"]) < set(rows[0])
    spec = TuneSpec.load(spec_path)
    for row in rows:
        assert row["status"] in ("done", "stopped")
        assert (row["status"] == "stopped") == (row["stopped_early"] == "True")
        assert (int(row["steps"]) < 512) == (row["status"] == "stopped") and int(row["budget"]) == 512
        assert math.isfinite(float(row["last_score"])) and float(row["best_score"]) >= float(row["last_score"])
        assert 1e-4 <= float(row["hyperparams.learning_rate"]) <= 3e-3
        assert json.loads(row["hyperparams.policy_kwargs.net_arch"]) in TINY["search"][
            "hyperparams.policy_kwargs.net_arch"]["choice"]
        curve = trial_curve(out / row["run_dir"], spec.seeds, spec.total_timesteps, "return")
        assert [s for s, _ in curve] == list(range(128, int(row["steps"]) + 1, 128))  # every eval interval
        tuning = json.loads((out / row["run_dir"] / "s0" / "tuning.json").read_text())
        assert tuning["seeds"] == [2000]
    assert any(r["status"] == "done" for r in rows)
    best = json.loads((out / "best.json").read_text())
    done = [r for r in rows if r["status"] == "done"]
    assert best["trial"] == max(done, key=lambda r: float(r["last_score"]))["trial"]
    assert math.isfinite(best["score"]) and best["complete"] and best["trials"] == 3
    cfg = resolve_config("ppo", "SliderCrankConstantSpeed-v0", overrides=best["config"])
    assert cfg["hyperparams"]["learning_rate"] == best["params"]["hyperparams.learning_rate"]
    assert cfg["hyperparams"]["policy_kwargs"]["net_arch"] == best["params"]["hyperparams.policy_kwargs.net_arch"]
    assert "total_timesteps" not in best["config"]
    assert resolve_config("ppo", "SliderCrankConstantSpeed-v0", config_file=out / "best_config.json")["n_envs"] == 4
    assert best["run_dirs"] == [f"trials/{best['trial']}/s0"]
    assert (out / best["run_dirs"][0] / "model.zip").is_file() and (out / best["run_dirs"][0] / "meta.json").is_file()
    assert json.loads((out / "spec.json").read_text())["search"] == TINY["search"]
    assert (out / "ray" / "study").is_dir()


def test_resume_of_a_finished_study_says_so(study, capsys):
    from benchmark.cli import main as cli

    spec, out = study
    before = (out / "trials.csv").stat().st_mtime_ns
    assert cli(["tune", str(spec), "--out", str(out), "--resume"]) == 0
    printed = capsys.readouterr().out
    assert "is finished (3 trials): nothing to resume" in printed and '"learning_rate"' in printed
    assert (out / "trials.csv").stat().st_mtime_ns == before
    assert cli(["tune", str(spec), "--out", str(out)]) == 2
    assert "already holds a study; pass --resume" in capsys.readouterr().err
    other = _write(out.parent, {**TINY, "num_samples": 4}, "other.json")
    assert cli(["tune", str(other), "--out", str(out), "--resume"]) == 2
    assert "another spec; differing keys: num_samples" in capsys.readouterr().err


def test_a_killed_trial_continues_from_its_checkpoint_and_reports_the_same(study, tmp_path):
    """A finished trial of the study, cut back to its checkpoint at step 256 (a kill just
    after the tuning evaluation at 384), run again as the restored trial: it continues from
    the checkpoint and gives the uninterrupted trial's tuning evaluations and reports."""
    import shutil

    from benchmark.tune import run_trial

    spec_path, out = study
    spec = TuneSpec.load(spec_path)
    best = json.loads((out / "best.json").read_text())
    done = out / "trials" / best["trial"]
    trial = tmp_path / best["trial"]
    shutil.copytree(done, trial)
    run = trial / "s0"
    for name in ("meta.json", "model.zip", "vecnormalize.pkl", "learning_curve.csv"):
        (run / name).unlink()
    assert sorted(p.name for p in (run / "checkpoints").glob("*.zip")) == ["model_256_steps.zip"]
    tuning = json.loads((run / "tuning.json").read_text())
    tuning["evaluations"] = tuning["evaluations"][:3]  # 128, 256, 384
    (run / "tuning.json").write_text(json.dumps(tuning))
    reports = []
    run_trial(spec, trial, best["params"], reports.append, trial_id=best["trial"])
    assert [r["timesteps"] for r in reports] == [384, 512]
    assert json.loads((run / "meta.json").read_text())["resumed_from_step"] == 256
    assert (run / "tuning.json").read_text() == (done / "s0" / "tuning.json").read_text()
    assert reports[-1]["return"] == best["score"]


@pytest.mark.parametrize("change, message", [
    ({"num_trials": 3}, "unknown key 'num_trials'; valid keys: _doc, name, algo, task"),
    ({"asha": {"grace": 128}}, "unknown key 'asha.grace'; valid keys: grace_period, reduction_factor, brackets"),
    ({"search": {"hyperparams.gamma": {"normal": [0.9, 0.1]}}},
     "unknown key 'search.hyperparams.gamma.normal'; valid keys: uniform, loguniform, randint, lograndint, choice"),
    ({"search": {"hyperparams.learning_rat": {"uniform": [0.1, 0.2]}}}, "unknown key 'hyperparams.learning_rat'"),
    ({"search": {"hyperparams.policy_kwargs.log_std": {"uniform": [-2, -1]}}},
     "unknown key 'hyperparams.policy_kwargs.log_std'; valid keys:"),
    ({"config": {"hyperparams": {"n_step": 32}}}, "config: unknown key 'hyperparams.n_step'; valid keys:"),
    ({"config": {"n_envs": 0}}, "config: n_envs must be a positive integer"),
    ({"search": {"n_envs": {"choice": [4, 0]}}}, "search.n_envs = 0: n_envs must be a positive integer"),
    ({"search": {"hyperparams.learning_rate": {"loguniform": [0, 1e-3]}}}, "loguniform must be \\[low, high\\]"),
    ({"search": {"hyperparams.n_epochs": {"randint": [3, 2.5]}}}, "randint must be \\[low, high\\], integers"),
    ({"search": {"total_timesteps": {"choice": [1, 2]}}}, "set by the spec"),
    ({"search": {}}, "search must be a non-empty JSON object"),
    ({"config": {"total_timesteps": 1000}}, "config.total_timesteps"),
    ({"tuning_seed_start": 995, "tuning_episodes": 10}, "are evaluation seeds"),
    ({"metric": "speed"}, "metric must be one of"),
    ({"algo": "dqn"}, "algo must be one of"),
    ({"task": "CartPole-v1"}, "task"),
    ({"asha": {"grace_period": 10_000}}, "asha.grace_period must be an integer in \\[1, the trial budget = 512\\]"),
    ({"asha": {"reduction_factor": 1}}, "asha.reduction_factor must be a number > 1"),
    ({"eval_interval": 1024}, "eval_interval must be an integer in \\[1, total_timesteps = 512\\]"),
    ({"seeds": [0, 0]}, "seeds must be a non-empty list of distinct integers"),
    ({"resources": {"cpus": 1}}, "resources: unknown key"),
])
def test_spec_errors_exit_2_naming_the_file_and_key(tmp_path, capsys, change, message):
    from benchmark.cli import main as cli

    path = _write(tmp_path, {**TINY, **change})
    assert cli(["tune", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"slidercrank tune: error: {path}: ")
    assert __import__("re").search(message, err), err
    assert not (tmp_path / "out").exists()  # checked before anything ran


def test_spec_file_errors(tmp_path, capsys):
    from benchmark.cli import main as cli

    for text, message in (("{not json", "invalid JSON at line 1"), ("[1]", "a tune spec must be a JSON object"),
                          ('{"algo": "ppo"}', "the spec needs key(s) task, search, total_timesteps")):
        path = tmp_path / "spec.json"
        path.write_text(text)
        assert cli(["tune", str(path)]) == 2
        assert f"{path}: {message}" in capsys.readouterr().err
    assert cli(["tune", str(tmp_path / "missing.json")]) == 2
    assert "missing.json: no such file" in capsys.readouterr().err


def test_resume_needs_a_study(tmp_path, capsys):
    from benchmark.cli import main as cli

    path = _write(tmp_path, TINY)
    assert cli(["tune", str(path), "--out", str(tmp_path / "none"), "--resume"]) == 2
    assert "holds no study" in capsys.readouterr().err


def test_tuning_seeds_are_not_evaluation_seeds():
    assert EVALUATION_SEEDS == tuple(range(1000, 1010))
    assert tuning_seeds(5) == [2000, 2001, 2002, 2003, 2004]
    assert not set(tuning_seeds(100)) & set(EVALUATION_SEEDS)
    with pytest.raises(ValueError, match=r"tuning seeds \[1009\] are evaluation seeds"):
        check_disjoint([1009, 1010])
    with pytest.raises(ValueError, match="evaluation seeds"):
        tuning_seeds(20, start=990)
    spec = TuneSpec.from_json(TINY)
    assert spec.tuning_seeds == [2000] and spec.mode == "max" and spec.budget == 512
    assert TuneSpec.from_json({**TINY, "tuning_seed_start": 1010, "tuning_episodes": 3}).tuning_seeds == [1010, 1011, 1012]


def test_shipped_specs_are_valid():
    pytest.importorskip("stable_baselines3")
    small = TuneSpec.load(CONFIGS / "ppo_slidercrank_small.json")
    assert (small.algo, small.task, small.total_timesteps) == ("ppo", "SliderCrank-v0", 200_000)
    assert small.asha is not None and not set(small.tuning_seeds) & set(EVALUATION_SEEDS)
    full = TuneSpec.load(CONFIGS / "ppo_slidercrank.json")
    assert full.num_samples > small.num_samples and full.budget > small.budget
    # a trial's config: the sampled values over the spec's block, the budget last
    values = {d.key: d.ends()[-1] for d in full.search}
    block = full.trial_overrides(values)
    assert block["total_timesteps"] == 4_000_000 and block["hyperparams"]["policy_kwargs"]["net_arch"]["pi"] == [256, 256]
