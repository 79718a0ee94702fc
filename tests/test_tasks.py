"""The task module (slidercrank_env/envs/tasks.py): its declarations drive the reward, the
info, the weights and the observation, and the recipes of docs/extending.md add a reward term
and an observation channel by editing that one module: a test takes the recipe's code
blocks from the document, applies them to a copy of the package and runs the copy's own
doctests and its info and evaluation tests."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from slidercrank_env.envs import env_config, make_layout, tasks

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "extending.md"
ENDING = "Finally, bump the env version if the task changed; retrain or re-tag the shipped agents."
#: The copy's own checks: its doctests and the tests of the info and the evaluation.
OWN_CHECKS = ["slidercrank_env/envs/single.py", "slidercrank_env/envs/vector.py", "slidercrank_env/envs/info.py",
              "slidercrank_env/envs/tasks.py", "slidercrank_env/evaluation.py", "tests/test_info.py",
              "tests/test_evaluation.py::test_rollouts_are_seeded_and_metrics_match_the_trajectory",
              "tests/test_evaluation.py::test_saturation_counts_the_bound_and_the_real_limits"]


def recipe_blocks(heading: str) -> list[str]:
    """The python code blocks of the recipe under ``## heading``, in order, as written."""
    text = DOC.read_text()
    section = text.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    assert section.rstrip().endswith(ENDING), heading
    blocks = re.findall(r"^( *)```python\n(.*?)^\1```", section, re.S | re.M)
    return [_dedent(code, len(indent)) for indent, code in blocks]


def _dedent(code: str, indent: int) -> str:
    """A code block as it goes into the source: the markdown list's indent removed."""
    return "".join(line[indent:] if line.strip() else "\n" for line in code.splitlines(keepends=True))


def _once(source: str, old: str, new: str) -> str:
    assert source.count(old) == 1, old
    return source.replace(old, new)


def _statement(source: str, start: str) -> str:
    """The source lines of the statement that begins a line with ``start``."""
    i = source.index("\n" + start) + 1
    j = i
    while True:
        j = source.index("\n", j) + 1
        if source[i:j].count("{") + source[i:j].count("(") == source[i:j].count("}") + source[i:j].count(")"):
            return source[i:j]


def _function_end(source: str, name: str) -> int:
    """Where the body of the top-level function ``name`` ends."""
    i = source.index(f"\ndef {name}(")
    return source.index("\n\n\n", i) + 1


def apply_reward_recipe(source: str, blocks: list[str]) -> str:
    formula, weights, worst, compute = blocks
    end = source.index("\n}\n", source.index("\nTERM_FORMULAS = {")) + 1  # at the end of TERM_FORMULAS
    source = source[:end] + formula + source[end:]
    for line in weights.splitlines(keepends=True):  # in each task of DEFAULT_WEIGHTS
        source = _once(source, _statement(source, line.split(":")[0] + ":"), line)
    source = _once(source, _statement(source, "WORST = "), worst)
    end = _function_end(source, "reward_terms")  # at the end of reward_terms
    return source[:end] + compute + source[end:]


def apply_observation_recipe(source: str, blocks: list[str]) -> str:
    names, encode, bound = blocks
    start = names.strip().split("[")[0]  # the return line of ObservationLayout.names
    line = next(ln for ln in source.splitlines(keepends=True) if ln.strip().startswith(start))
    source = _once(source, line, names)
    i = source.index("\ndef encode_columns(")  # just before the loop that writes the previous actions
    j = source.index("\n    for i in range(n_act):\n", i) + 1
    source = source[:j] + encode + source[j:]
    return _once(source, "        high[:2] = 1.0\n", "        high[:2] = 1.0\n" + bound)  # after cos/sin's bound


REWARD_PROBE = """
import gymnasium as gym, numpy as np
import slidercrank_env
from slidercrank_env.envs.single import SliderCrankEnv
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
assert "| deflection | abs(w(l/2)) / w_fail" in SliderCrankEnv.__doc__  # the reward table's new row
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


def _run_recipe(tmp_path, apply, blocks, probe):
    """Apply the recipe to a copy of the package and run ``probe`` and the copy's own checks
    on it as plain Python (NUMBA_DISABLE_JIT): the same source, no compile."""
    copy = tmp_path / "slidercrank_env"
    shutil.copytree(ROOT / "slidercrank_env", copy, ignore=shutil.ignore_patterns("__pycache__"))
    (tmp_path / "tests").mkdir()
    for test in ("test_info.py", "test_evaluation.py"):
        shutil.copy(ROOT / "tests" / test, tmp_path / "tests" / test)
    path = copy / "envs" / "tasks.py"
    path.write_text(apply(path.read_text(), blocks))
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1", "PYTHONPATH": str(tmp_path)}
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=600, env=env,
                         cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    checks = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=",
                             "--doctest-modules", "--rootdir", str(tmp_path), *OWN_CHECKS],
                            capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert checks.returncode == 0, checks.stdout[-3000:]
    return run.stdout


def test_declarations_drive_the_weights_and_the_failure_cost():
    cfg = env_config("SliderCrank-v0")
    assert set(cfg["reward_weights"]) == set(tasks.REWARD_TERMS) == set(tasks.DEFAULT_WEIGHTS["SliderCrank-v0"])
    assert set(env_config("SliderCrankConstantSpeed-v0")["reward_weights"]) == set(tasks.REWARD_TERMS) - {"tracking"}
    assert tasks.worst_step_cost(tasks.DEFAULT_WEIGHTS["SliderCrank-v0"]) == pytest.approx(5.35)
    assert tasks.worst_step_cost(tasks.DEFAULT_WEIGHTS["SliderCrankConstantSpeed-v0"]) == pytest.approx(2.35)
    assert [tasks.TERM[name] for name in tasks.REWARD_TERMS] == list(range(len(tasks.REWARD_TERMS)))
    assert tasks.REWARD_TERMS == tuple(tasks.TERM_FORMULAS) == tuple(tasks.WORST)


def test_the_reward_terms_drive_the_env_docstrings_reward_tables():
    from slidercrank_env.envs.single import SliderCrankConstantSpeedEnv, SliderCrankEnv

    for cls in (SliderCrankEnv, SliderCrankConstantSpeedEnv):
        doc = cls.__doc__
        assert "{" + "reward_table}" not in doc and "{" + "info_table}" not in doc
        rows = [line.split("|")[1].strip() for line in doc.splitlines() if line.strip().startswith("| ")]
        for name in tasks.REWARD_TERMS:
            assert rows.count(name) == 1, (cls.__name__, name)
        weights = tasks.DEFAULT_WEIGHTS[cls._task]
        assert f"({tasks.worst_step_cost(weights):g} with the default weights)" in " ".join(doc.split())


def test_the_recipe_adds_a_reward_term_by_editing_tasks_py_only(tmp_path):
    """docs/extending.md's recipe applied to a copy of the package: the new term is in the
    info of the single and the vector env, in the reward table of the env docstring and
    enters the reward with its weight; the copy's own checks pass."""
    blocks = recipe_blocks("Adding a reward term")
    out = _run_recipe(tmp_path, apply_reward_recipe, blocks, REWARD_PROBE.format(root=str(tmp_path)))
    assert out.startswith("ok ")


def test_the_recipe_adds_an_observation_channel_by_editing_tasks_py_only(tmp_path):
    """docs/extending.md's recipe for an observation channel applied to a copy of the
    package: in both tasks and both kinds, the single and the vector env observe cos 2θ
    just before the previous actions, inside its bounds, and the rest of the vector keeps
    its meaning; the copy's own checks pass."""
    blocks = recipe_blocks("Adding an observation channel")
    before = {(env_id, kind): make_layout(env_id, observation=kind).names
              for env_id in tasks.DEFAULT_WEIGHTS for kind in tasks.KINDS}
    probe = OBSERVATION_PROBE.format(root=str(tmp_path), before=before)
    assert _run_recipe(tmp_path, apply_observation_recipe, blocks, probe).strip() == "ok"
