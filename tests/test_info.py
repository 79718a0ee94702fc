"""The lazy info dict (envs/info.py): built on first read, a plain dict in every other way."""

from __future__ import annotations

import copy
import json
import pickle

import gymnasium as gym
import numpy as np
import pytest

import slidercrank_env  # noqa: F401
from slidercrank_env.envs.info import INFO_KEYS, LazyInfo, lazy_info
from slidercrank_env.envs.tasks import REWARD_TERMS

KEYS = frozenset({"a", "b"})


def _counted():
    calls = []

    def build(arg):
        calls.append(arg)
        return {"a": arg, "b": [arg]}
    return build, calls


def test_reads_build_once_and_other_keys_build_nothing():
    build, calls = _counted()
    info = lazy_info(KEYS, build, 7, "a", 7)
    assert isinstance(info, dict) and len(info) == 2 and "a" in info and "b" in info
    assert "episode" not in info and info.get("episode") is None and info.get("x", 3) == 3
    info["episode"] = {"r": 1.0}  # what Monitor / RecordEpisodeStatistics do at an episode end
    assert info["episode"] == {"r": 1.0} and len(info) == 3
    assert calls == []
    assert info["a"] == 7 and info["b"] == [7] and calls == [7]
    assert list(info) == ["a", "b", "episode"]  # the step's entries first, as in a plain dict
    assert dict(info) == {"a": 7, "b": [7], "episode": {"r": 1.0}} and calls == [7]


@pytest.mark.parametrize("use", [
    lambda d: dict(d), lambda d: {**d}, lambda d: list(d.items()), lambda d: list(d.values()),
    lambda d: list(d.keys()), lambda d: sorted(d), lambda d: repr(d), lambda d: d.copy(), lambda d: d == {},
    lambda d: copy.copy(d), lambda d: copy.deepcopy(d), lambda d: pickle.loads(pickle.dumps(d)),
    lambda d: json.dumps(d), lambda d: d | {}, lambda d: d.pop("a"), lambda d: d.popitem(),
    lambda d: d.setdefault("a", 0), lambda d: d.update(a=1), lambda d: d.__delitem__("a"),
])
def test_every_way_of_reading_sees_the_entries(use):
    build, calls = _counted()
    info = lazy_info(KEYS, build, 5, "a", 5)
    use(info)
    assert calls == [5]
    plain = build(5)
    fresh = lazy_info(KEYS, build, 5, "a", 5)
    assert dict(fresh) == plain and repr(fresh) == repr(plain) and json.dumps(fresh) == json.dumps(plain)


def test_copies_and_pickles_are_plain_dicts():
    build, _ = _counted()
    info = lazy_info(KEYS, build, 1, "a", 1)
    for other in (pickle.loads(pickle.dumps(info)), copy.copy(info), copy.deepcopy(info), info.copy()):
        assert type(other) is dict and other == {"a": 1, "b": [1]}
    assert lazy_info(KEYS, build, 1, "a", 1) == lazy_info(KEYS, build, 1, "a", 1) != lazy_info(KEYS, build, 2, "a", 2)
    assert LazyInfo({"x": 1}) == {"x": 1} and len(LazyInfo()) == 0  # the constructor: nothing lazy


def test_setting_a_lazy_key_first_builds_then_overrides():
    build, calls = _counted()
    info = lazy_info(KEYS, build, 2, "a", 2)
    info["a"] = "mine"
    assert calls == [2] and info == {"a": "mine", "b": [2]}
    info = lazy_info(KEYS, build, 3, "a", 3)
    del info["b"]
    assert info == {"a": 3}
    with pytest.raises(KeyError):
        lazy_info(KEYS, build, 3, "a", 3)["missing"]
    with pytest.raises(TypeError):
        lazy_info(KEYS, build, 3, "a", 3)[["unhashable"]]


def test_single_env_info_is_the_step_snapshot():
    """An info read after later steps still holds its own step's values."""
    env = gym.make("SliderCrank-v0")
    env.reset(seed=0)
    action = np.array([0.5, -0.3], dtype=np.float32)
    infos, states = [], []
    for _ in range(3):
        infos.append(env.step(action)[4])
        states.append(env.unwrapped.state)
    for k, (info, y) in enumerate(zip(infos, states), start=1):
        assert list(info) == list(INFO_KEYS)
        assert info["t"] == pytest.approx(0.01 * k)
        assert info["theta"] == y[0] and info["theta_dot"] == y[2]
        assert np.array_equal(info["q"], y[1:2]) and np.array_equal(info["q_dot"], y[3:])
        assert info["torque"] == pytest.approx(0.5) and info["saturated"] is False
        assert list(info["reward_terms"]) == list(REWARD_TERMS)
    infos[0]["q"][0] = 1.0  # arrays are the info's own
    assert infos[1]["q"][0] != 1.0 and env.unwrapped.state[1] != 1.0


def test_vector_env_info_is_the_step_snapshot():
    envs = gym.make_vec("SliderCrank-v0", num_envs=3, vectorization_mode="vector_entry_point")
    envs.reset(seed=1)
    first = envs.step(np.zeros((3, 2), dtype=np.float32))[4]
    states = envs.unwrapped.states
    envs.step(np.ones((3, 2), dtype=np.float32))
    assert np.array_equal(first["theta"], states[:, 0]) and np.array_equal(first["q"], states[:, 1:2])
    assert first["t"].tolist() == pytest.approx([0.01] * 3) and first["_t"].all()
    assert first["reward_terms"]["effort"].tolist() == [0.0] * 3


def test_wrappers_that_add_keys_work():
    env = gym.wrappers.RecordEpisodeStatistics(gym.make("SliderCrank-v0", max_episode_steps=5))
    env.reset(seed=0)
    for _ in range(5):
        *_, truncated, info = env.step(np.zeros(2, dtype=np.float32))
    assert truncated and info["episode"]["l"] == 5 and set(INFO_KEYS) < set(info)
