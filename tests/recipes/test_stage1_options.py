"""Stage I options of the recipes: ``auto`` reads the per-env defaults of ``c2l.yaml``."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "recipes"))

from utils import read_config, stage1_options  # noqa: E402


@pytest.fixture(scope="module")
def cfg():
    return read_config("c2l")


def test_auto_takes_each_envs_measured_defaults(cfg):
    assert stage1_options(cfg, "Linear") == {"regression": "linear", "aggregate": "pooled", "group_steps": None}
    assert stage1_options(cfg, "LunarLanderContinuous")["aggregate"] == "episodes"
    assert stage1_options(cfg, "AntBullet") == {"regression": "linear", "aggregate": "episodes", "group_steps": 3000}


def test_explicit_options_override_the_defaults_and_do_not_inherit_the_group_steps(cfg):
    pooled = stage1_options({**cfg, "aggregate": "pooled"}, "AntBullet")
    assert pooled == {"regression": "linear", "aggregate": "pooled", "group_steps": None}
    grouped = stage1_options({**cfg, "regression": "nonlinear", "aggregate": "episodes", "group_steps": 400}, "Linear")
    assert grouped == {"regression": "nonlinear", "aggregate": "episodes", "group_steps": 400}
    unknown = stage1_options({"regression": "auto", "aggregate": "auto"}, "SomeEnv")
    assert unknown == {"regression": "nonlinear", "aggregate": "pooled", "group_steps": None}
