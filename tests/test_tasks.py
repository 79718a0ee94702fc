"""The task module (slidercrank_env/envs/tasks.py): its declarations drive the reward, the
info, the weights and the observation, and the recipes of docs/extending.md add a reward term
and an observation channel by editing that one module."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from slidercrank_env.envs import env_config, make_layout, tasks

ROOT = Path(__file__).resolve().parents[1]

# the recipe of docs/extending.md, "Adding a reward term", as edits of tasks.py
REWARD_RECIPE = [
    ('REWARD_TERMS = ("vibration", "tracking", "effort", "rate")',
     'REWARD_TERMS = ("vibration", "tracking", "effort", "rate", "deflection")'),
    ('V0: {"vibration": 1.0, "tracking": 3.0, "effort": 0.05, "rate": 0.05},',
     'V0: {"vibration": 1.0, "tracking": 3.0, "effort": 0.05, "rate": 0.05, "deflection": 0.0},'),
    ('CONSTANT_SPEED: {"vibration": 1.0, "effort": 0.05, "rate": 0.05},',
     'CONSTANT_SPEED: {"vibration": 1.0, "effort": 0.05, "rate": 0.05, "deflection": 0.0},'),
    ('"effort": 1.0, "rate": 1.0}', '"effort": 1.0, "rate": 1.0, "deflection": 1.0}'),
    ('        W[rate, b] /= task.n_actions\n',
     '        W[rate, b] /= task.n_actions\n'
     '    deflection = r.terms + TERM.deflection\n'
     '    for b in range(b0, b1):\n'
     '        W[deflection, b] = abs(W[r.w_mid, b]) / task.w_fail\n'),
]

_PREV_ACTIONS = ("    for i in range(n_act):\n        for k in range(m):\n            b = cols[k]\n"
                 "            out[b, j + i] = X[r_prev + i, b]\n")
# the recipe of docs/extending.md, "Adding an observation channel", as edits of tasks.py
OBSERVATION_RECIPE = [
    ('        return tuple(head + body + [f"prev_{a}" for a in self.action_names])',
     '        return tuple(head + body + ["cos_2theta"] + [f"prev_{a}" for a in self.action_names])'),
    (_PREV_ACTIONS,
     "    for k in range(m):\n        b = cols[k]\n        out[b, j] = out[b, 0] * out[b, 0] - out[b, 1] * out[b, 1]\n"
     "    j += 1\n" + _PREV_ACTIONS),
    ("        high[:2] = 1.0\n", '        high[:2] = 1.0\n        high[self.names.index("cos_2theta")] = 1.0\n'),
]

REWARD_PROBE = """
import gymnasium as gym, numpy as np
import slidercrank_env
assert slidercrank_env.__file__.startswith({root!r}), slidercrank_env.__file__
a = np.array([0.3, -0.2], dtype=np.float32)
plain = gym.make("SliderCrank-v0"); plain.reset(seed=4)
_, r0, _, _, info0 = plain.step(a)
w = 0.7
env = gym.make("SliderCrank-v0", reward_weights={{"deflection": w}}); env.reset(seed=4)
_, r1, _, _, info = env.step(a)
l = env.unwrapped.params.l
assert list(info["reward_terms"]) == ["vibration", "tracking", "effort", "rate", "deflection"]
term = info["reward_terms"]["deflection"]
assert term == abs(info["w_mid"]) / (0.1 * l), (term, info["w_mid"])
assert info0["reward_terms"]["deflection"] == term  # weight 0 by default: computed, not counted
assert abs(r1 - (r0 - w * term)) <= 1e-12 * abs(r0), (r0, r1, term)
venv = gym.make_vec("SliderCrank-v0", num_envs=2, vectorization_mode="vector_entry_point",
                    reward_weights={{"deflection": w}})
venv.reset(seed=4)
_, _, _, _, vinfo = venv.step(np.tile(a, (2, 1)))
assert vinfo["reward_terms"]["deflection"].shape == (2,) and vinfo["reward_terms"]["_deflection"].all()
print("ok", term)
"""

OBSERVATION_PROBE = """
import gymnasium as gym, numpy as np
import slidercrank_env
assert slidercrank_env.__file__.startswith({root!r}), slidercrank_env.__file__
before = {before!r}
for env_id in ("SliderCrank-v0", "SliderCrankConstantSpeed-v0"):
    for kind in ("state", "sensors"):
        env = gym.make(env_id, observation=kind, obs_noise=0.0)
        lay = env.unwrapped.layout
        old = before[env_id, kind]
        assert lay.names == old[:-lay.n_actions] + ("cos_2theta",) + old[-lay.n_actions:], lay.names
        i = lay.names.index("cos_2theta")
        assert env.observation_space.shape == (len(old) + 1,)
        assert env.observation_space.high[i] == 1.0 and env.observation_space.low[i] == -1.0
        assert i in lay.measured
        obs, info = env.reset(seed=3)
        a = np.array([0.3, -0.2][-lay.n_actions:], dtype=np.float32)
        for _ in range(3):
            obs, _, _, _, info = env.step(a)
            assert obs.shape == (len(old) + 1,) and env.observation_space.contains(obs)
            assert abs(obs[i] - np.cos(2 * info["theta"])) <= 1e-6, (obs[i], info["theta"])
            assert np.array_equal(lay.decode(obs)["prev_action"], a)
        venv = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", observation=kind)
        vobs, _ = venv.reset(seed=3)
        vobs, _, _, _, vinfo = venv.step(np.tile(a, (2, 1)))
        assert vobs.shape == (2, len(old) + 1)
        assert np.all(np.abs(vobs[:, i] - np.cos(2 * vinfo["theta"])) <= 1e-6), (vobs[:, i], vinfo["theta"])
print("ok")
"""


def _run_recipe(tmp_path, recipe, probe):
    """Apply ``recipe`` (edits of tasks.py) to a copy of the package and run ``probe`` on the
    copy as plain Python (NUMBA_DISABLE_JIT): the same source, no compile."""
    copy = tmp_path / "slidercrank_env"
    shutil.copytree(ROOT / "slidercrank_env", copy, ignore=shutil.ignore_patterns("__pycache__"))
    path = copy / "envs" / "tasks.py"
    source = path.read_text()
    for old, new in recipe:
        assert source.count(old) == 1, old
        source = source.replace(old, new)
    path.write_text(source)
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1", "PYTHONPATH": str(tmp_path)}
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=600, env=env,
                         cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    return run.stdout


def test_declarations_drive_the_weights_and_the_failure_cost():
    cfg = env_config("SliderCrank-v0")
    assert set(cfg["reward_weights"]) == set(tasks.REWARD_TERMS) == set(tasks.DEFAULT_WEIGHTS["SliderCrank-v0"])
    assert set(env_config("SliderCrankConstantSpeed-v0")["reward_weights"]) == set(tasks.REWARD_TERMS) - {"tracking"}
    assert tasks.worst_step_cost(tasks.DEFAULT_WEIGHTS["SliderCrank-v0"]) == pytest.approx(5.35)
    assert tasks.worst_step_cost(tasks.DEFAULT_WEIGHTS["SliderCrankConstantSpeed-v0"]) == pytest.approx(2.35)
    assert [tasks.TERM[name] for name in tasks.REWARD_TERMS] == list(range(len(tasks.REWARD_TERMS)))


def test_the_recipe_adds_a_reward_term_by_editing_tasks_py_only(tmp_path):
    """docs/extending.md's recipe applied to a copy of the package: the new term is in the
    info of the single and the vector env and enters the reward with its weight. Run as
    plain Python (NUMBA_DISABLE_JIT): the same source, no compile."""
    doc = (ROOT / "docs" / "extending.md").read_text()
    assert "REWARD_TERMS = (\"vibration\", \"tracking\", \"effort\", \"rate\", \"deflection\")" in doc
    assert "W[deflection, b] = abs(W[r.w_mid, b]) / task.w_fail" in doc
    out = _run_recipe(tmp_path, REWARD_RECIPE, REWARD_PROBE.format(root=str(tmp_path)))
    assert out.startswith("ok ")


def test_the_recipe_adds_an_observation_channel_by_editing_tasks_py_only(tmp_path):
    """docs/extending.md's recipe for an observation channel applied to a copy of the
    package: in both tasks and both kinds, the single and the vector env observe cos 2θ
    just before the previous actions, inside its bounds, and the rest of the vector keeps
    its meaning."""
    doc = (ROOT / "docs" / "extending.md").read_text()
    for _, new in OBSERVATION_RECIPE:
        for line in new.splitlines():
            if "cos_2theta" in line or "out[b, 0] * out[b, 0]" in line:
                assert line.strip() in doc, line
    before = {(env_id, kind): make_layout(env_id, observation=kind).names
              for env_id in tasks.DEFAULT_WEIGHTS for kind in tasks.KINDS}
    out = _run_recipe(tmp_path, OBSERVATION_RECIPE, OBSERVATION_PROBE.format(root=str(tmp_path), before=before))
    assert out.strip() == "ok"
