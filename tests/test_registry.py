"""The baseline registry: keyed by each class's own name, the oracles derived from it, and
docs/extending.md's recipe for a new baseline applied to a copy of the packages, whose own
contract tests then run on the new controller."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import baselines

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "extending.md"
ENDING = "Finally, bump the env version if the task changed; retrain or re-tag the shipped agents."


def test_the_registry_is_keyed_by_each_class_own_name():
    for name, (cls, options) in baselines.BASELINES.items():
        assert baselines.registered_name(cls, options) == name
        if "variant" not in options:
            assert cls.name == name
    assert list(baselines.BASELINES) == [baselines.registered_name(c, o) for c, o in baselines.REGISTERED]
    assert baselines.ORACLES == ("optimum", "best-return", "reference")
    assert all(callable(getattr(baselines.BASELINES[n][0], "applies", None)) for n in baselines.ORACLES)
    assert baselines.make("smc-eq", "SliderCrankConstantSpeed-v0").name == "smc-eq"


def test_the_mpc_and_the_best_return_refuse_terms_they_do_not_model():
    from baselines.mpc import _weights
    from baselines.optimum import StepCost

    with pytest.raises(ValueError, match=r"does not model the term\(s\) \['deflection'\]"):
        _weights(None, {"vibration": 1.0, "effort": 0.05, "rate": 0.05, "deflection": 0.5})
    assert _weights(None, {"vibration": 1.0, "effort": 0.05, "rate": 0.05, "deflection": 0.0}) == {
        "vibration": 1.0, "effort": 0.05, "rate": 0.05}

    class Fake:
        unwrapped = type("U", (), {"config": {"reward_weights": {"vibration": 1.0, "effort": 0.0, "rate": 0.0,
                                                                 "deflection": 1.0}}})()

    with pytest.raises(ValueError, match="not \\['deflection'\\]"):
        StepCost.of_env(Fake())


def recipe_blocks() -> list[str]:
    section = DOC.read_text().split("## Adding a baseline\n", 1)[1].split("\n## ", 1)[0]
    assert section.rstrip().endswith(ENDING)
    blocks = re.findall(r"^( *)```python\n(.*?)^\1```", section, re.S | re.M)
    return [textwrap.dedent(code) for _indent, code in blocks]


def test_the_recipe_adds_a_baseline_that_every_command_and_contract_test_takes_up(tmp_path):
    module, import_line, entry = recipe_blocks()
    copy = tmp_path / "baselines"
    shutil.copytree(ROOT / "baselines", copy, ignore=shutil.ignore_patterns("__pycache__"))
    (copy / "skyhook.py").write_text(module)
    init = (copy / "__init__.py").read_text()
    anchor = "from .sliding_mode import SlidingMode\n"
    assert init.count(anchor) == 1 and init.count("    (Reference, {}),\n") == 1
    init = init.replace(anchor, anchor + import_line)
    init = init.replace("    (Reference, {}),\n", "    (Reference, {}),\n" + entry)
    (copy / "__init__.py").write_text(init)
    (tmp_path / "tests").mkdir()
    shutil.copy(ROOT / "tests" / "test_baselines.py", tmp_path / "tests" / "test_baselines.py")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    probe = ("import baselines, numpy as np\n"
             "from slidercrank_env import evaluation as E\n"
             f"assert baselines.__file__.startswith({str(tmp_path)!r})\n"
             "for env_id in ('SliderCrank-v0', 'SliderCrankConstantSpeed-v0'):\n"
             "    assert 'skyhook' in baselines.applicable(env_id)\n"
             "ev = E.evaluate(baselines.make('skyhook', 'SliderCrankConstantSpeed-v0'), 'SliderCrankConstantSpeed-v0',\n"
             "                seeds=[1000])\n"
             "open_loop = E.evaluate(baselines.make('open-loop', 'SliderCrankConstantSpeed-v0'),\n"
             "                       'SliderCrankConstantSpeed-v0', seeds=[1000])\n"
             "assert ev.metrics[0]['rms_w_mm'] < open_loop.metrics[0]['rms_w_mm']\n"
             "from benchmark.policy_sets import select\n"
             "assert 'skyhook' in [e.name for e in select(None, 'SliderCrank-v0')[0]]\n"
             "print('ok')\n")
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=600, env=env,
                         cwd=tmp_path)
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr[-3000:]
    checks = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=",
                             "--rootdir", str(tmp_path), "tests/test_baselines.py", "-k", "skyhook"],
                            capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert checks.returncode == 0, checks.stdout[-3000:]
    assert re.search(r"\b6 passed\b", checks.stdout), checks.stdout[-500:]  # 3 contract tests x 2 tasks
