"""Tests of saving and loading demonstrations: exact round trips (memmap and Minari), refusals."""
from __future__ import annotations

import json

import pytest
import torch

from c2l_rl.data.collection import collect_demonstrations
from c2l_rl.data.storage import (
    METADATA_FILE,
    load_demonstration_metadata,
    load_demonstrations,
    save_demonstrations,
)
from c2l_rl.envs.linear import LinearSystemEnv
from c2l_rl.envs.registry import make_env

EXPERT = LinearSystemEnv().expert_policy()
CONFOUNDING = dict(duration=3, distribution="laplace", scale=0.4)


@pytest.fixture(scope="module")
def data():
    def factory(limits=iter([6, 9, 13] * 10)):
        return make_env("Linear", max_steps=next(limits))

    return collect_demonstrations(factory, EXPERT, 4, max_steps=20, seed=0, num_envs=3, confounding=CONFOUNDING)


def assert_identical(a, b):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        assert torch.equal(a[key], b[key]), key


def test_memmap_round_trip_is_exact(data, tmp_path):
    assert not data["collector", "mask"].all()  # padding is part of the round trip
    meta = {"env": "Linear", "confounding": CONFOUNDING, "seed": 0}
    path = save_demonstrations(data, tmp_path / "demos", metadata=meta)
    loaded = load_demonstrations(path)
    assert_identical(loaded, data)
    loaded.set("iv_lag", torch.zeros(loaded.shape, dtype=torch.int64))  # unlocked: annotations can be added
    record = load_demonstration_metadata(path)
    assert record["env"] == "Linear" and record["confounding"] == CONFOUNDING and record["seed"] == 0
    assert record["shape"] == [4, 13] and record["num_steps"] == int(data["collector", "mask"].sum())
    assert "torchrl" in record["versions"] and "action" in record["keys"]
    assert json.loads((path / METADATA_FILE).read_text()) == record
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos"]  # no staging directory is left
    # a loaded (memory-mapped) dataset saves elsewhere as it is
    assert_identical(load_demonstrations(save_demonstrations(loaded, tmp_path / "copy")), loaded)


def test_overwrite_and_refusals(data, tmp_path):
    path = save_demonstrations(data, tmp_path / "demos")
    with pytest.raises(ValueError, match="overwrite=True"):
        save_demonstrations(data, path)
    save_demonstrations(data[:2], path, overwrite=True)
    assert_identical(load_demonstrations(path), data[:2])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos"]
    (tmp_path / "other").mkdir()
    with pytest.raises(ValueError, match="refusing"):
        save_demonstrations(data, tmp_path / "other", overwrite=True)
    with pytest.raises(ValueError, match="not a demonstrations directory"):
        load_demonstrations(tmp_path / "other")
    with pytest.raises(ValueError, match="not a demonstrations directory"):
        load_demonstration_metadata(tmp_path / "other")
    with pytest.raises(ValueError, match="JSON"):
        save_demonstrations(data, tmp_path / "x", metadata={"f": object()})
    with pytest.raises(ValueError, match="JSON"):
        save_demonstrations(data, tmp_path / "x", metadata={"f": float("nan")})
    with pytest.raises(ValueError, match="missing the keys"):
        save_demonstrations(data.exclude("expert_action"), tmp_path / "y")
    with pytest.raises(ValueError, match=r"\[N, T\]"):
        save_demonstrations(data[0], tmp_path / "y")
    with pytest.raises(ValueError, match="format"):
        save_demonstrations(data, tmp_path / "y", format="hdf5")
    with pytest.raises(ValueError, match="format='minari'"):
        save_demonstrations(data, tmp_path / "y", env_name="Linear")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_minari_format_round_trip(data, tmp_path):
    pytest.importorskip("minari")
    pytest.importorskip("h5py")
    from c2l_rl.data.minari import from_minari

    written = save_demonstrations(data, "c2l/linear-test-v0", format="minari", env_name="Linear",
                                  root=tmp_path, metadata={"seed": 0})
    assert written.total_episodes == 4
    back = from_minari("c2l/linear-test-v0", root=tmp_path)
    assert back.shape == data.shape and bool((back == data).all())
    with pytest.raises(ValueError):
        save_demonstrations(data, "c2l/linear-test-v0", format="minari", root=tmp_path)
