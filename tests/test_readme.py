"""The README's "Use your own data" example runs as written (in a fresh process, a temporary Minari root)."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _block(heading: str) -> str:
    text = README.read_text()
    section = text[text.index(heading):]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, f"no python block under {heading!r}"
    return match.group(1)


@pytest.mark.slow
def test_use_your_own_data_example_runs(tmp_path):
    pytest.importorskip("minari")
    pytest.importorskip("mujoco")
    code = _block("## Use your own data")
    env = {**os.environ, "MINARI_DATASETS_PATH": str(tmp_path), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", "import torch; torch.set_num_threads(1)\n" + code],
                         capture_output=True, text=True, env=env, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "PolicyEvaluation(HalfCheetah-v5" in out.stdout
    assert (tmp_path / "c2l" / "halfcheetah-confounded-v0").exists()  # written to the given root, not ~/.minari
    # only the library's own output: no torchrl INFO lines, no MuJoCo compiler warnings, no pybullet lines
    for stray in ("[torchrl][INFO]", "settotalmass", "argv[0]", "pybullet build time"):
        assert stray not in out.stdout + out.stderr, stray
    again = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600,
                           cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]  # the example can be run twice (overwrite=True)
