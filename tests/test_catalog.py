"""agents/trained/README.md is written from the run folders: the recipe shown is the one recorded."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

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


def test_the_shipped_catalog_is_up_to_date():
    assert (TRAINED / "README.md").read_text() == catalog.markdown(TRAINED)
