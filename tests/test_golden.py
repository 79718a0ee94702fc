"""The golden trajectories: fixed-seed rollouts of both tasks, single and vector, over the
options that select the step kernel's code paths (tests/golden.py), reproduce bit for bit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from golden import rollouts

GOLDEN = Path(__file__).parent / "data" / "golden.npz"


@pytest.fixture(scope="module")
def golden():
    with np.load(GOLDEN) as data:
        return dict(data)


def test_golden_trajectories_are_reproduced_bit_for_bit(golden):
    now = rollouts()
    assert sorted(now) == sorted(golden)
    differ = [k for k in golden if not np.array_equal(now[k], golden[k], equal_nan=True)]
    assert differ == [], f"{len(differ)} arrays differ, e.g. {differ[:5]}"
