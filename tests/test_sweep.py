"""``slidercrank sweep``: a grid of tiny trainings on local Ray, resume after a kill, spec validation."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmark.sweep import SweepSpec, read_trial

TINY = Path(__file__).resolve().parents[1] / "agents" / "configs" / "sweeps" / "tiny.json"
pytestmark = pytest.mark.xdist_group("ray")  # one worker: the module fixture's sweep runs once

RUN_FILES = ("model.zip", "vecnormalize.pkl", "meta.json", "config.json", "evaluations.npz", "learning_curve.csv")


def _tiny(**changes) -> SweepSpec:
    return SweepSpec.from_json({**json.loads(TINY.read_text()), **changes})


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The four tiny trainings through the CLI, which starts (and stops) its own local Ray."""
    pytest.importorskip("ray")
    pytest.importorskip("stable_baselines3")
    from benchmark.cli import main as cli

    out = tmp_path_factory.mktemp("sweep") / "tiny"
    assert cli(["sweep", str(TINY), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the sweeps that run from Python (run_sweep uses a running Ray as it is),
    started after the CLI's sweep has started and shut down its own."""
    ray = pytest.importorskip("ray")
    pytest.importorskip("stable_baselines3")
    ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


def _parameters(run_dir: Path) -> list[np.ndarray]:
    from agents.policy import load_agent

    return [p.detach().numpy().copy() for p in load_agent(run_dir).model.policy.parameters()]


def _stamps(run_dir: Path) -> dict[str, int]:
    return {name: (run_dir / name).stat().st_mtime_ns for name in (*RUN_FILES, "trial.json")}


def test_four_tiny_trainings_run_as_tune_trials(uninterrupted):
    import ray

    assert not ray.is_initialized()  # the sweep shut down the Ray instance it started
    rows = json.loads((uninterrupted / "summary.json").read_text())
    assert [r["trial"] for r in rows] == ["ppo_SliderCrankConstantSpeed-v0_s0", "ppo_SliderCrankConstantSpeed-v0_s1",
                                          "sac_SliderCrankConstantSpeed-v0_s0", "sac_SliderCrankConstantSpeed-v0_s1"]
    assert all(r["status"] == "done" and np.isfinite(r["final_eval_return"]) for r in rows)
    assert [r["final_eval_timestep"] for r in rows] == [256, 256, 300, 300]
    csv_rows = (uninterrupted / "summary.csv").read_text().strip().splitlines()
    assert len(csv_rows) == 5 and csv_rows[0].startswith("trial,algo,task,seed,")
    assert json.loads((uninterrupted / "spec.json").read_text())["seeds"] == [0, 1]
    assert any((uninterrupted / "ray").iterdir())
    for row in rows:
        run_dir = uninterrupted / row["run_dir"]
        assert all((run_dir / name).is_file() for name in RUN_FILES)
        meta = json.loads((run_dir / "meta.json").read_text())
        assert (meta["algo"], meta["seed"], meta["total_timesteps"]) == (row["algo"], row["seed"],
                                                                        row["final_eval_timestep"])
        assert read_trial(run_dir)["config"]["seed"] == row["seed"]
        assert json.loads((run_dir / "config.json").read_text())["n_envs"] == (2 if row["algo"] == "ppo" else 1)
    assert rows[0]["final_eval_return"] != rows[1]["final_eval_return"]  # the seeds differ


def test_killed_sweep_resumes_without_retraining_and_matches(uninterrupted, local_ray, tmp_path):
    """Seed 0 of the tiny grid (a PPO and a SAC trial), "killed" after the PPO trial and in the
    middle of the SAC one (after its checkpoint at step 152), then resumed: the SAC trial
    continues from its checkpoint, and both give the uninterrupted sweep's results."""
    out = tmp_path / "tiny"
    from benchmark.sweep import run_sweep

    first = run_sweep(_tiny(seeds=[0], exclude=[{"algo": "sac"}]), out, progress=False)
    assert [r["status"] for r in first] == ["done"]
    finished = {r["trial"]: _stamps(out / r["run_dir"]) for r in first}
    name = "sac_SliderCrankConstantSpeed-v0_s0"
    partial = out / "trials" / name
    shutil.copytree(uninterrupted / "trials" / name, partial)
    for leftover in ("trial.json", "meta.json", "model.zip", "vecnormalize.pkl", "learning_curve.csv"):
        (partial / leftover).unlink()
    assert [p.name for p in (partial / "checkpoints").glob("*.zip")] == ["model_152_steps.zip"]
    with pytest.raises(ValueError, match="--resume"):
        run_sweep(_tiny(seeds=[0]), out, progress=False)

    rows = run_sweep(_tiny(seeds=[0]), out, resume=True, progress=False)
    assert [r["trial"] for r in rows] == ["ppo_SliderCrankConstantSpeed-v0_s0", name]
    assert [r["status"] for r in rows] == ["done"] * 2
    assert {r["trial"]: _stamps(out / r["run_dir"]) for r in rows[:1]} == finished
    assert read_trial(partial) is not None
    assert json.loads((partial / "meta.json").read_text())["resumed_from_step"] == 152
    reference = [r for r in json.loads((uninterrupted / "summary.json").read_text()) if r["seed"] == 0]
    assert [r["final_eval_return"] for r in rows] == [r["final_eval_return"] for r in reference]
    for row in rows:
        ours, theirs = out / row["run_dir"], uninterrupted / row["run_dir"]
        for key in ("timesteps", "results"):
            assert np.array_equal(np.load(ours / "evaluations.npz")[key], np.load(theirs / "evaluations.npz")[key])
        assert all(np.array_equal(a, b) for a, b in zip(_parameters(ours), _parameters(theirs)))


def test_a_trial_folder_of_another_config_is_trained_afresh(tmp_path):
    pytest.importorskip("stable_baselines3")
    from benchmark.sweep import execute_trial

    trial = _tiny(algos=["ppo"], seeds=[0]).trials()[0]
    run_dir = tmp_path / trial.trial_id
    run_dir.mkdir()
    (run_dir / "config.json").write_text("{}")
    record = execute_trial(trial.config(), run_dir)
    assert record["final_eval_timestep"] == 256 and read_trial(run_dir) == json.loads(json.dumps(record))
    assert json.loads((run_dir / "config.json").read_text())["seed"] == 0
    assert "resumed_from_step" not in json.loads((run_dir / "meta.json").read_text())


def test_a_failing_trial_is_retried_and_reported(local_ray, tmp_path):
    from benchmark.sweep import run_sweep

    spec = _tiny(algos=["ppo"], seeds=[0], config={"ppo": {"total_timesteps": 64, "hyperparams": {"n_steps": "many"}}})
    rows = run_sweep(spec, tmp_path / "bad", progress=False)
    assert rows[0]["status"] == "failed" and rows[0]["error"]
    assert read_trial(tmp_path / "bad" / rows[0]["run_dir"]) is None
    error_files = list((tmp_path / "bad" / "ray").glob("*/*/error.txt"))
    assert len(error_files) == 1 and "Failure # 2" in error_files[0].read_text()  # max_failures = 1: two attempts


def test_grid_expansion_names_and_exclusion():
    spec = SweepSpec.from_json({"algos": ["ppo", "sac"], "tasks": ["SliderCrank-v0", "slidercrank_env:SliderCrankConstantSpeed-v0"],
                                "seeds": [0, 1, 2], "env_options": [{}, {"obs_noise": 0.01}],
                                "exclude": [{"algo": "sac", "task": "SliderCrank-v0"}, {"seed": 2, "algo": "ppo"}]})
    trials = spec.trials()
    assert len(trials) == 2 * 2 * 2 + 1 * 2 * 3
    assert trials[0].trial_id == "ppo_SliderCrank-v0_env0_s0"
    assert {t.task for t in trials if t.algo == "sac"} == {"SliderCrankConstantSpeed-v0"}
    assert not any(t.algo == "ppo" and t.seed == 2 for t in trials)
    noisy = [t for t in trials if t.trial_id.endswith("_env1_s0")][0]
    assert noisy.overrides["env_kwargs"] == {"obs_noise": 0.01} and noisy.env_options == {"obs_noise": 0.01}
    assert spec.resources == {"cpu": 1, "gpu": 0} and spec.name == "sweep"
    shipped = SweepSpec.load(TINY.parent / "seeds.json")
    assert len(shipped.trials()) == 15 and shipped.name == "seeds"


def test_config_blocks_merge_under_overrides():
    spec = SweepSpec.from_json({"algos": ["ppo"], "tasks": ["SliderCrank-v0"], "seeds": [0],
                                "config": {"ppo": {"n_envs": 4, "hyperparams": {"n_steps": 32}}},
                                "overrides": [{"hyperparams": {"n_steps": 64}}, {"hyperparams": {"gamma": 0.9}}]})
    first, second = spec.trials()
    assert (first.trial_id, second.trial_id) == ("ppo_SliderCrank-v0_hp0_s0", "ppo_SliderCrank-v0_hp1_s0")
    assert first.overrides["hyperparams"] == {"n_steps": 64} and first.overrides["n_envs"] == 4
    assert second.overrides["hyperparams"] == {"n_steps": 32, "gamma": 0.9}


@pytest.mark.parametrize("change, match", [
    ({"algo": ["ppo"]}, "unknown spec key.*'algo'.*valid"),
    ({"algos": ["dqn"]}, "algos"),
    ({"algos": ["ppo", "ppo"]}, "algos must not repeat"),
    ({"tasks": ["CartPole-v1"]}, "tasks"),
    ({"seeds": []}, "seeds"),
    ({"seeds": [0, 0]}, "seeds must not repeat"),
    ({"seeds": [1.5]}, "seeds"),
    ({"seeds": [True]}, "seeds"),
    ({"env_options": {}}, "env_options"),
    ({"overrides": [{"learning_rat": 1}]}, "learning_rat"),
    ({"config": {"dqn": {}}}, "config"),
    ({"exclude": [{"algorithm": "ppo"}]}, "exclude: unknown key"),
    ({"exclude": [{"seed": 0}, {"seed": 1}]}, "no trial"),
    ({"resources": {"cpus": 2}}, "resources: unknown key"),
    ({"resources": {"cpu": 0}}, "resources.cpu"),
    ({"resources": {"gpu": -1}}, "resources.gpu"),
    ({"max_failures": -1}, "max_failures"),
    ({"max_concurrent": 0}, "max_concurrent"),
    ({"torch_threads": 0}, "torch_threads"),
    ({"name": "a/b"}, "name"),
])
def test_spec_errors_name_the_field(change, match):
    with pytest.raises(ValueError, match=match):
        _tiny(**change)


def test_spec_file_errors(tmp_path):
    for text, match in (("{not json", "not valid JSON"), ("[1, 2]", "JSON object"),
                        ('{"algos": ["ppo"], "seeds": [0]}', r"needs key\(s\) \['tasks'\]")):
        path = tmp_path / "spec.json"
        path.write_text(text)
        with pytest.raises(ValueError, match=match):
            SweepSpec.load(path)
    with pytest.raises(TypeError, match="unexpected keyword argument 'seed'"):
        SweepSpec(name="x", algos=("ppo",), tasks=("SliderCrank-v0",), seed=(0,))


def test_ray_is_imported_only_when_a_sweep_runs():
    code = ("import sys, slidercrank_env, benchmark.sweep; from benchmark.cli import build_parser; "
            "build_parser('sweep').format_help(); assert 'ray' not in sys.modules, 'ray imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)


def test_missing_ray_names_the_extra(monkeypatch):
    from benchmark import sweep

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r'pip install -e "\.\[ray\]"'):
        sweep._import_ray()
