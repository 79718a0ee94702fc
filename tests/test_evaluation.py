"""The evaluation protocol: seeds, metrics against hand computations, CLI outputs."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import slidercrank_env  # noqa: F401
from benchmark import reporting as R
from slidercrank_env import evaluation as E
from slidercrank_env.envs.tasks import REWARD_TERMS

V0, CS = "SliderCrank-v0", "SliderCrankConstantSpeed-v0"
SHORT = {"max_episode_steps": 60}


class Constant:
    """A policy that always returns the same action (any object with predict will do)."""

    name = "constant"

    def __init__(self, action):
        self.action = np.asarray(action, dtype=np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return self.action.copy(), state


def test_default_seeds_and_bad_counts():
    assert E.default_seeds(3) == [1000, 1001, 1002]
    assert E.default_seeds(2, start=7) == [7, 8]
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="n_episodes"):
            E.default_seeds(bad)


def test_aggregate_is_the_t_interval():
    out = E.aggregate([1.0, 2.0, 3.0])
    t_975_2dof = math.sqrt(2 * 0.95**2 / (1 - 0.95**2))  # 2 dof: F(t) = 1/2 + t / (2 sqrt(2 + t^2))
    assert out["mean"] == 2.0 and out["std"] == 1.0 and out["n"] == 3
    assert out["ci95"] == pytest.approx(t_975_2dof / math.sqrt(3), rel=1e-9)
    one = E.aggregate([5.0, float("nan")])  # non-finite values are left out
    assert one["mean"] == 5.0 and one["n"] == 1 and math.isnan(one["ci95"])
    assert E.aggregate([])["n"] == 0


def test_settling_time_and_chattering_index_by_hand():
    t = np.arange(1, 501) * 0.01
    w = 0.01 * np.exp(-t)  # crosses the 1 mm band at ln 10 s
    ts = E.settling_time(t, w, band=1e-3)
    assert math.log(10) < ts <= math.log(10) + 0.01 + 1e-12
    assert E.settling_time(t, np.zeros_like(t), 1e-3) == 0.0
    assert E.settling_time(t, 0.01 * np.sin(t), 1e-3) == pytest.approx(5.01)  # never settles
    assert E.chattering_index(np.array([1.0, -1.0] * 50), 1.0) == 2.0  # limit to limit every step
    assert E.chattering_index(np.full(10, 3.0), 1.0) == 0.0
    assert E.chattering_index(np.arange(11.0), 5.0) == pytest.approx(0.2)


def test_rollouts_are_seeded_and_metrics_match_the_trajectory():
    pol = Constant([0.3])
    a = E.evaluate(pol, CS, SHORT, seeds=[11, 12])
    b = E.evaluate(pol, CS, SHORT, seeds=[11, 12])
    c = E.evaluate(pol, CS, SHORT, seeds=[13])
    for ta, tb in zip(a.trajectories, b.trajectories):
        np.testing.assert_array_equal(ta.w_mid, tb.w_mid)
    assert not np.array_equal(a.trajectories[0].w_mid, c.trajectories[0].w_mid)
    untimed = [[{k: v for k, v in m.items() if k not in ("decision_us", *E.GAPS)} for m in ev.metrics] for ev in (a, b)]
    assert untimed[0] == untimed[1]  # everything but the wall time (and the gap, NaN without an optimum)
    tr, m = a.trajectories[0], a.metrics[0]
    assert tr.length == 60 and tr.truncated and not tr.terminated
    np.testing.assert_allclose(np.diff(tr.t), 0.01)
    np.testing.assert_allclose(tr.voltage, 300.0)
    assert m["rms_w_mm"] == pytest.approx(1e3 * np.sqrt(np.mean(tr.w_mid**2)))
    assert m["peak_w_mm"] == pytest.approx(1e3 * np.max(np.abs(tr.w_mid)))
    assert m["energy_voltage"] == pytest.approx(60 * 300.0**2 * 0.01)
    assert m["return"] == pytest.approx(float(np.sum(tr.reward)))
    assert m["chattering"] == 0.0 and m["saturation"] == 0.0 and m["speed_err_pct"] == 0.0
    assert set(tr.reward_terms) == set(REWARD_TERMS)


def test_saturation_counts_the_bound_and_the_real_limits():
    on_bound = E.evaluate(Constant([0.0, 1.0]), V0, SHORT, seeds=[1])  # on the bound, not clipped
    clipped = E.evaluate(Constant([0.0, 1.7]), V0, SHORT, seeds=[1])  # clipped by the env
    assert on_bound.metrics[0]["saturation"] == 1.0 and clipped.metrics[0]["saturation"] == 1.0
    assert not on_bound.trajectories[0].saturated.any() and clipped.trajectories[0].saturated.all()
    ideal = E.evaluate(Constant([0.0, 1.7]), V0, {**SHORT, "ideal_actuators": True}, seeds=[1])
    assert ideal.metrics[0]["saturation"] == 0.0 and ideal.metrics[0]["over_limit"] == 1.0
    assert on_bound.metrics[0]["over_limit"] == 0.0
    assert ideal.ideal and not on_bound.ideal


def test_a_failed_episode_is_recorded():
    ev = E.evaluate(Constant([200.0]), CS, {"ideal_actuators": True}, seeds=[3])
    tr = ev.trajectories[0]
    assert tr.terminated and tr.length < 500 and ev.metrics[0]["failed"] == 1.0
    assert np.max(np.abs(tr.w_mid)) > 0.03


def test_baselines_and_sb3_models_through_the_same_evaluator():
    from stable_baselines3 import PPO

    import baselines
    from agents.policy import NormalizedPolicy

    fl = E.evaluate(baselines.make("fl", V0), V0, SHORT, seeds=[1000])
    assert fl.name == "fl" and fl.trajectories[0].action.shape == (60, 2)
    env = gym.make(CS)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, seed=0, device="cpu")
    raw = E.evaluate(model, CS, SHORT, seeds=[1000], name="ppo")
    size = env.observation_space.shape[0]
    wrapped = NormalizedPolicy(model, np.zeros(size, np.float32), np.ones(size, np.float32), 10.0, 0.0,
                               {"env_id": CS, "algo": "ppo"})
    same = E.evaluate(wrapped, CS, SHORT, seeds=[1000], name="ppo")
    np.testing.assert_array_equal(raw.trajectories[0].action, same.trajectories[0].action)
    shifted = NormalizedPolicy(model, np.full(size, 0.5, np.float32), np.ones(size, np.float32), 10.0, 0.0,
                               {"env_id": CS, "algo": "ppo"})
    moved = E.evaluate(shifted, CS, SHORT, seeds=[1000], name="ppo")
    assert not np.array_equal(raw.trajectories[0].action, moved.trajectories[0].action)


def test_bad_arguments():
    with pytest.raises(ValueError, match="policy"):
        E.evaluate(object(), CS)
    with pytest.raises(ValueError, match="seeds"):
        E.evaluate(Constant([0.0]), CS, seeds=[])
    with pytest.raises(ValueError, match="settle_fraction"):
        E.evaluate(Constant([0.0]), CS, seeds=[1], settle_fraction=2.0)


def test_tables_files_and_figures(tmp_path):
    a = E.evaluate(Constant([0.0]), CS, SHORT, seeds=[1, 2], name="zero")
    b = E.evaluate(Constant([0.2]), CS, SHORT, seeds=[1, 2], name="push")
    md = R.markdown_table([a, b])
    assert md.count("\n") == 3 and "| zero |" in md and "rms_w_mm [mm]" in md
    rows = list(csv.DictReader(open(R.write_csv([a, b], tmp_path / "s.csv"))))
    assert [r["policy"] for r in rows] == ["zero", "push"]
    assert float(rows[0]["rms_w_mm"]) == pytest.approx(a.summary()["rms_w_mm"]["mean"])
    per = list(csv.DictReader(open(R.write_csv([a, b], tmp_path / "e.csv", per_episode=True))))
    assert len(per) == 4 and per[1]["seed"] == "2"
    data = json.loads(R.write_json([a], tmp_path / "a.json", extra={"command": "x"}).read_text())
    assert data["command"] == "x" and data["evaluations"][0]["seeds"] == [1, 2]
    npz = np.load(R.save_trajectories([a], tmp_path / "t.npz"))
    np.testing.assert_array_equal(npz["0/1/w_mid"], a.trajectories[0].w_mid)
    for fn in (R.plot_time_histories, R.plot_phase_plane, R.plot_metric_bars):
        path = fn([a, b], tmp_path / f"{fn.__name__}.png")
        assert path.stat().st_size > 10_000


def test_cli_evaluate_and_compare(tmp_path, capsys):
    from benchmark import compare, evaluate

    out = tmp_path / "ev"
    assert evaluate.main(["--policy", "smc-eq", "--episodes", "2", "--ideal-actuators", "--out", str(out),
                          "--no-progress", "--env-kwargs", '{"omega_ref": 0.3}']) == 0
    assert "smc-eq" in capsys.readouterr().out
    for name in ("summary.csv", "episodes.csv", "evaluation.json", "trajectories.npz", "time_histories.png",
                 "phase_plane.png"):
        assert (out / name).is_file(), name
    meta = json.loads((out / "evaluation.json").read_text())
    assert meta["evaluations"][0]["env_id"] == CS and meta["evaluations"][0]["config"]["omega_ref"] == 0.3
    out2 = tmp_path / "cmp"
    assert compare.main(["--policies", "open-loop", "pi-dvf", "--envs", CS, "--actuators", "real",
                         "--episodes", "1", "--out", str(out2), "--no-progress"]) == 0
    rows = list(csv.DictReader(open(out2 / "comparison.csv")))
    assert [r["policy"] for r in rows] == ["pi-dvf", "open-loop"]  # sorted by RMS w(l/2)
    assert "| pi-dvf |" in (out2 / "comparison.md").read_text()
    assert (out2 / "comparison_bars.png").is_file()
    software = json.loads((out2 / "comparison.json").read_text())["software"]
    assert set(software) == {"python", *R.SOFTWARE} and software["numpy"] == np.__version__
    assert (out2 / f"time_histories_{CS}_real.png").is_file()
    with pytest.raises(ValueError, match="policies"):
        compare.plan(["smc-sign"], [V0], ["real"], {})
    with pytest.raises(ValueError, match="policy") as unknown:
        evaluate.load_policy("lqr")
    assert "shipped agent" not in str(unknown.value)
    with pytest.raises(ValueError, match="the shipped agent is agents/trained/ppo_slidercrank$"):
        evaluate.load_policy("ppo_slidercrank")
    assert evaluate.main(["--policy", "lqr", "--episodes", "1", "--no-progress"]) == 2
    assert "error: policy must be one of" in capsys.readouterr().err


def test_cli_runs_a_saved_sb3_agent_beside_the_baselines(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from benchmark import compare, evaluate

    folder = tmp_path / "ppo-cs"
    folder.mkdir()
    venv = VecNormalize(DummyVecEnv([lambda: gym.make(CS)]))
    PPO("MlpPolicy", venv, n_steps=64, batch_size=32, seed=0, device="cpu").save(folder / "model.zip")
    venv.save(str(folder / "vecnormalize.pkl"))
    (folder / "meta.json").write_text(json.dumps({"env_id": f"slidercrank_env:{CS}", "algo": "ppo",
                                                  "env_kwargs": {"max_episode_steps": 40}}))
    out = tmp_path / "cmp"
    assert compare.main(["--policies", "open-loop", str(folder / "model.zip"), "--envs", CS, "--actuators", "real",
                         "--episodes", "1", "--out", str(out), "--no-progress"]) == 0
    rows = list(csv.DictReader(open(out / "comparison.csv")))
    assert sorted((r["policy"], r["env"]) for r in rows) == [("open-loop", CS), ("ppo-cs", CS)]
    for gap in ("rms_gap_pct", "return_gap_pct"):  # no yardstick row: hidden floors on each row's episodes
        gaps = {r["policy"]: float(r[gap]) for r in rows}
        assert gaps["open-loop"] > 30.0 and np.isfinite(gaps["ppo-cs"])
    assert all(float(r["decision_us"]) > 0 for r in rows)
    assert evaluate.main(["--policy", str(folder), "--episodes", "1", "--out", str(tmp_path / "ev"),
                          "--no-progress"]) == 0
    assert json.loads((tmp_path / "ev" / "evaluation.json").read_text())["evaluations"][0]["env_id"] == CS
    # a speed asked for replaces the agent's saved distribution of speeds, and is recorded
    meta = json.loads((folder / "meta.json").read_text())
    (folder / "meta.json").write_text(json.dumps({**meta, "env_kwargs": {"max_episode_steps": 40,
                                                                         "omega_ref_range": [0.1, 0.45]}}))
    assert evaluate.main(["--policy", str(folder), "--episodes", "1", "--out", str(tmp_path / "ev2"), "--no-progress",
                          "--env-kwargs", '{"omega_ref": 0.25}']) == 0
    used = json.loads((tmp_path / "ev2" / "evaluation.json").read_text())["evaluations"][0]
    assert used["env_kwargs"] == {"max_episode_steps": 40, "omega_ref": 0.25}
    assert used["config"]["omega_ref"] == 0.25 and used["config"]["omega_ref_range"] is None


def test_episode_options_given_replace_the_saved_ones_of_their_group():
    from benchmark.evaluate import episode_kwargs

    saved = {"omega_ref_range": [0.1, 0.45], "randomize": {"EI": [0.9, 1.1]}, "obs_noise": 0.01, "params": {"n_modes": 2}}
    assert episode_kwargs(saved, {}) == saved
    assert episode_kwargs(saved, {"omega_ref": 0.3}) == {"randomize": {"EI": [0.9, 1.1]}, "obs_noise": 0.01,
                                                        "params": {"n_modes": 2}, "omega_ref": 0.3}
    assert episode_kwargs({"omega_ref": 0.3}, {"omega_ref_range": [0.2, 0.3]}) == {"omega_ref_range": [0.2, 0.3]}
    assert episode_kwargs(saved, {"randomize": None, "action_delay": 1})["randomize"] is None
    with pytest.raises(ValueError, match="omega_ref=0.3 and omega_ref_range=.* conflict"):
        gym.make(CS, omega_ref=0.3, omega_ref_range=[0.1, 0.45])


def test_default_compare_plan_covers_every_applicable_baseline():
    import baselines
    from benchmark import compare
    from benchmark.evaluate import is_agent_spec

    jobs = compare.plan(None, [V0, CS], ["real", "ideal"], {"omega_ref": 0.35})
    baseline_jobs = [(s, e, kw["ideal_actuators"]) for s, e, kw in jobs if not is_agent_spec(s)]
    agent_jobs = [kw for s, e, kw in jobs if is_agent_spec(s)]
    assert agent_jobs and all(kw["omega_ref"] == 0.35 and "omega_ref_range" not in kw and "randomize" not in kw
                              for kw in agent_jobs)  # every row of a table runs the table's task
    expected = [(n, e, ideal) for e in (V0, CS) for ideal in (False, True)
                for n in baselines.applicable(e, {"ideal_actuators": ideal, "omega_ref": 0.35}, oracles=True)]
    assert sorted(baseline_jobs) == sorted(expected)
    assert ("optimum", CS, False) in baseline_jobs  # the RMS floor row: constant speed, real limits only
    assert not any(s == "optimum" and (e == V0 or ideal) for s, e, ideal in baseline_jobs)
    assert {("best-return", CS, False), ("best-return", CS, True), ("reference", V0, False)} <= set(baseline_jobs)
    assert not any(s == "reference" and e == CS or s == "best-return" and e == V0 for s, e, _ideal in baseline_jobs)


def test_imports_stay_light():
    code = ("import sys, slidercrank_env.evaluation, benchmark.evaluate, benchmark.compare; "
            "heavy = [m for m in ('torch', 'stable_baselines3', 'matplotlib', 'baselines') if m in sys.modules]; "
            "print(heavy); sys.exit(bool(heavy))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


class Recorder(Constant):
    """A constant policy that records the env it is bound to and takes a known time per call."""

    def __init__(self, action, pause=0.0):
        super().__init__(action)
        self.bound, self.pause = [], pause

    def bind_episode(self, env):
        self.bound.append((env.unwrapped.state.copy(), env.unwrapped.config["omega_ref"]))

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        import time

        time.sleep(self.pause)
        return super().predict(observation, state, episode_start, deterministic)


def test_bind_hook_and_decision_cost():
    pol = Recorder(np.array([0.25], dtype=np.float64), pause=0.002)
    ev = E.evaluate(pol, CS, SHORT, seeds=[5, 6])
    assert len(pol.bound) == 2  # once per episode, right after the reset
    env = gym.make(CS)
    env.reset(seed=6)
    np.testing.assert_array_equal(pol.bound[1][0], env.unwrapped.state)
    assert all(m["decision_us"] >= 2000.0 for m in ev.metrics)  # each call sleeps 2 ms
    assert ev.trajectories[0].decision_seconds.shape == (60,)
    assert ev.trajectories[0].action.dtype == np.float64 and ev.trajectories[0].voltage[0] == 250.0
    fast = E.evaluate(Constant([0.25]), CS, SHORT, seeds=[5])
    assert 0 < fast.metrics[0]["decision_us"] < 2000.0
    assert set(ev.summary()) == set(E.METRICS) and {"decision_us", *E.GAPS} <= set(E.METRICS)


def test_optimality_gap_per_episode():
    floor = E.evaluate(Constant([0.0]), CS, SHORT, seeds=[1, 2], name="optimum")
    best = E.evaluate(Constant([0.05]), CS, SHORT, seeds=[1, 2], name="best-return")
    other = E.evaluate(Constant([0.3]), CS, SHORT, seeds=[1, 2], name="push")
    elsewhere = E.evaluate(Constant([0.3]), CS, {**SHORT, "omega_ref": 0.3}, seeds=[1, 2], name="slow")
    shorter = E.evaluate(Constant([0.3]), CS, {"max_episode_steps": 30}, seeds=[1, 2], name="short")
    assert all(math.isnan(m["rms_gap_pct"]) for m in other.metrics)
    E.add_optimality_gaps([floor, best, other, elsewhere, shorter])
    for m, f, b in zip(other.metrics, floor.metrics, best.metrics):
        assert m["rms_gap_pct"] == pytest.approx(100 * (m["rms_w_mm"] / f["rms_w_mm"] - 1), rel=1e-12)
        assert m["return_gap_pct"] == pytest.approx(100 * (b["return"] - m["return"]) / abs(b["return"]), rel=1e-12)
        assert m["return_gap_pct"] > 0  # a constant 0.3 costs more effort than 0.05
    assert [m["rms_gap_pct"] for m in floor.metrics] == [0.0, 0.0]
    assert [m["return_gap_pct"] for m in best.metrics] == [0.0, 0.0]
    assert all(math.isnan(m[gap]) for m in elsewhere.metrics + shorter.metrics for gap in E.GAPS)  # other episodes
    assert other.summary()["rms_gap_pct"]["mean"] == pytest.approx(np.mean([m["rms_gap_pct"] for m in other.metrics]))
    tables = R.headline_tables([floor, other])
    assert f"**{CS}, real actuators**" in tables and "| push |" in tables
    assert R.LABELS["return_gap_pct"] in tables and R.LABELS["rms_gap_pct"] in tables


def test_compare_shows_the_yardsticks_and_both_gaps(tmp_path):
    from benchmark import compare

    out = tmp_path / "cmp"
    readme = tmp_path / "README.md"
    start, end = R.readme_markers("headline")
    readme.write_text(f"intro\n{start}\nold table\n{end}\nrest\n")
    assert compare.main(["--policies", "open-loop", "optimum", "best-return", "--envs", CS, "--actuators", "real",
                         "--episodes", "2", "--out", str(out), "--no-progress", "--readme", str(readme)]) == 0
    table = (out / "headline.md").read_text().split("\n\n", 2)[2].strip()
    assert readme.read_text() == f"intro\n{start}\n{table}\n{end}\nrest\n"
    assert [line.split(" | ")[1] for line in table.splitlines()[2:]] == ["`best-return`", "`optimum`", "`open-loop`"]
    rows = {r["policy"]: r for r in csv.DictReader(open(out / "comparison.csv"))}
    assert list(rows) == ["best-return", "optimum", "open-loop"]  # best return first
    assert float(rows["optimum"]["rms_gap_pct"]) == 0.0 and float(rows["best-return"]["return_gap_pct"]) == 0.0
    assert float(rows["optimum"]["return_gap_pct"]) > 0.0 and float(rows["best-return"]["rms_gap_pct"]) > 0.0
    assert float(rows["open-loop"]["rms_gap_pct"]) > 30.0 and float(rows["open-loop"]["return_gap_pct"]) > 30.0
    per = list(csv.DictReader(open(out / "episodes.csv")))
    opt = {r["seed"]: float(r["rms_w_mm"]) for r in per if r["policy"] == "optimum"}
    best = {r["seed"]: float(r["return"]) for r in per if r["policy"] == "best-return"}
    for r in per:
        if r["policy"] == "open-loop":
            assert float(r["rms_gap_pct"]) == pytest.approx(100 * (float(r["rms_w_mm"]) / opt[r["seed"]] - 1), rel=1e-9)
            assert float(r["return_gap_pct"]) == pytest.approx(
                100 * (best[r["seed"]] - float(r["return"])) / abs(best[r["seed"]]), rel=1e-9)
    text = (out / "comparison.md").read_text()
    assert "| optimum |" in text and R.LABELS["return_gap_pct"] in text and "decision" in text


def test_compare_gives_an_agent_on_its_own_episodes_its_gaps():
    from benchmark.evaluate import hidden_floors

    delayed = E.evaluate(Constant([0.1]), CS, {**SHORT, "action_delay": 2}, seeds=[1, 2], name="agent")
    floors = hidden_floors([delayed], [1, 2], progress=False)
    assert sorted(f.name for f in floors) == ["best-return", "optimum"]
    assert all(E.same_episodes(delayed, f) and f.trajectories[0].length == 60 for f in floors)  # its own time limit
    E.add_optimality_gaps([delayed] + floors)
    assert all(m["rms_gap_pct"] > 0 and m["return_gap_pct"] > 0 for m in delayed.metrics)
    free = E.evaluate(Constant([0.0, 0.1]), V0, SHORT, seeds=[1])
    assert [f.name for f in hidden_floors([free], [1], progress=False)] == ["reference"]


def test_solver_fallbacks_are_counted_per_episode():
    """A policy that reports fallbacks (fallback_count(state)) gets them as a metric; others 0."""

    class Counting:
        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            count = 0 if state is None else state + 1
            return np.zeros(1, np.float32), count

        def fallback_count(self, state):
            return state // 4                      # every fourth decision "failed"

    class Plain(Counting):
        fallback_count = None

    kwargs = {"max_episode_steps": 20}
    counted = E.evaluate(Counting(), "SliderCrankConstantSpeed-v0", kwargs, seeds=[1, 2])
    assert [m["fallbacks"] for m in counted.metrics] == [19 // 4, 19 // 4]
    plain = E.evaluate(Plain(), "SliderCrankConstantSpeed-v0", kwargs, seeds=[1])
    assert plain.metrics[0]["fallbacks"] == 0 and "fallbacks" in E.METRICS
