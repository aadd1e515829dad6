"""A non-editable install carries everything ``python -m memctrl.train`` needs, configs included."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_runs_the_toy_pipeline_from_outside_the_checkout(tmp_path):
    wheels, source = tmp_path / "wheels", tmp_path / "source"
    # Built from a copy: setuptools writes build/ and *.egg-info beside the sources, which must stay clean.
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(".git", ".venv", "build", "outputs", "runs",
                                                                 "*.egg-info", "__pycache__"))  # fmt: skip
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels), str(source)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = wheels.glob("memctrl-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for expected in ("configs/default.yaml", "configs/backbone/hf.yaml", "configs/env/babyai_eb.yaml",
                     "configs/expert/oracle.yaml", "configs/eb_alfred_qwen2_5_vl_7b.yaml",
                     "collectors/expert.py", "losses/bce.py", "memctrl/train.py",
                     "memctrl/backbones/eb_prompts/eb_alfred.json", "memctrl/agent/shipped/model.safetensors",
                     "memctrl/agent/shipped/PROVENANCE.json", "memctrl/agent/shipped/tokenizer.json"):  # fmt: skip
        assert expected in names, expected
    site = tmp_path / "site"
    install = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                             capture_output=True, text=True, timeout=300)  # fmt: skip
    assert install.returncode == 0, install.stderr[-2000:]
    elsewhere, out = tmp_path / "elsewhere", tmp_path / "run"
    elsewhere.mkdir()
    # The installed copy comes first on the path and the checkout is nowhere on it: the run must find its code
    # and its configs in the install alone.
    program = (
        f"import sys; sys.path.insert(0, {str(site)!r}); sys.path = [p for p in sys.path if p not in ('', {str(ROOT)!r})]; "
        f"import memctrl; assert memctrl.__file__.startswith({str(site)!r}), memctrl.__file__; "
        f"sys.argv = ['memctrl.train', '--config-name', 'toy', 'output_dir={out}', 'eval.methods=[none,complete]', 'logger.backend=']; "
        "import runpy; runpy.run_module('memctrl.train', run_name='__main__')"
    )  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-c", program], cwd=elsewhere, capture_output=True, text=True, timeout=300,
                          env=env)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert set(json.loads((out / "results.json").read_text())["methods"]) == {"none", "complete"}
