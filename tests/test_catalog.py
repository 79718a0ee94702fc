"""agents/trained/README.md is written from the run folders: the recipe shown is the one recorded."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
from pathlib import Path

import pytest

from agents import catalog

TRAINED = Path(__file__).resolve().parents[1] / "agents" / "trained"


def test_the_catalog_reads_each_agent_from_its_run_folders(tmp_path):
    source = TRAINED / "ppo_slidercrank"
    for seed in (0, 1):
        shutil.copytree(source / f"seed{seed}", tmp_path / "agent" / f"seed{seed}")
    for seed, per_s in ((0, 23456.0), (1, 12345.0)):
        meta = json.loads((tmp_path / "agent" / f"seed{seed}" / "meta.json").read_text())
        (tmp_path / "agent" / f"seed{seed}" / "meta.json").write_text(json.dumps({**meta, "steps_per_s": per_s}))
    r = catalog.row(tmp_path / "agent")
    assert r["seeds"] == 2 and r["algo"] == meta["algo"] and r["env"] == meta["env_id"].split(":")[-1]
    assert r["steps_per_s"] == "12,345–23,456" and r["timesteps"] == f"{meta['total_timesteps']:,}"
    assert "--seed S" in r["command"] and "--out" not in r["command"]
    page = catalog.markdown(tmp_path)
    assert "| `agent` |" in page and page.count("\n| `") == 1 and "`slidercrank train" in page


def test_a_residual_agent_shows_the_baseline_it_corrects_and_its_options(tmp_path):
    run = tmp_path / "agent"
    shutil.copytree(TRAINED / "ppo_slidercrank" / "seed0", run)
    meta = json.loads((run / "meta.json").read_text())
    spec = {"base": "pi-dvf", "scale": [0.2, 1.0],
            "base_options": {"speed_bandwidth": 80, "added_damping": 0.0, "computed_torque": True}}
    (run / "meta.json").write_text(json.dumps({**meta, "residual": spec}))
    assert catalog.row(run)["residual"] == "pi-dvf (added_damping 0, computed_torque true, speed_bandwidth 80)"
    (run / "meta.json").write_text(json.dumps({**meta, "residual": {"base": "fl", "scale": 0.5}}))
    assert catalog.row(run)["residual"] == "fl"


def test_the_shipped_catalog_is_up_to_date():
    assert (TRAINED / "README.md").read_text() == catalog.markdown(TRAINED)


@pytest.mark.parametrize("run", sorted(p.parent for p in TRAINED.glob("*/seed*/meta.json")),
                         ids=lambda run: f"{run.parent.name}/{run.name}")
def test_every_shipped_seed_is_its_command_on_the_committed_configs(run, monkeypatch):
    """`slidercrank train --algo A --env ID --seed S` (plus the variant's --config or --residual)
    resolves to the config the seed trained with: no step, env-count or hyperparameter override."""
    pytest.importorskip("stable_baselines3")
    from agents import train as T

    parser = argparse.ArgumentParser()
    T.configure_parser(parser)
    words = shlex.split((run / "command.txt").read_text())
    assert words[:2] == ["slidercrank", "train"]
    args = parser.parse_args(words[2:])
    assert args.timesteps is None and args.n_envs is None and args.residual_scale is None
    monkeypatch.chdir(TRAINED.parents[1])
    assert all(os.path.dirname(path) == "agents/configs" for path in args.config or [])
    overrides = T._merged_overrides(None, T._residual_arg(args), args.timesteps, args.n_envs)
    resolved = T.resolve_config(args.algo, args.env, args.config, overrides)
    saved = json.loads((run / "config.json").read_text())
    assert saved["seed"] == args.seed
    assert T.differing_keys(saved, resolved) == ["seed"]
