"""Every Python recipe of the README runs as written, with what the set-up commands install
(the test extra holds the set-up command's pandas and matplotlib). The run folders the
recipes read (runs/default, runs/quick_2d) are made first by shortened versions of the
README's own commands, in a scratch folder; the SLURM recipe needs a cluster and is only
compiled."""

import os
import re
from pathlib import Path

import pytest

import asm_rs

ROOT = Path(__file__).resolve().parent.parent
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(encoding="utf-8"), re.S)


def test_the_readme_has_its_recipes():
    assert len(BLOCKS) >= 3


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    """A folder with runs/default and runs/quick_2d, as the README's commands make them
    (shortened: the recipes only read them)."""
    d = tmp_path_factory.mktemp("readme")
    scene = asm_rs.Scene.load(ROOT / "examples" / "scenes" / "default_2d.toml")
    asm_rs.run_scene(scene.with_changes(prepare={"equilibration_strain": 0.01}, run={"strain": 0.01}), d / "runs" / "default")
    sweep = asm_rs.Sweep.load(ROOT / "examples" / "sweeps" / "quick_2d.toml")
    short = asm_rs.Sweep.from_dict({"scene": str(ROOT / "examples" / "scenes" / "default_2d.toml"),
                                    "set": {"prepare.equilibration_strain": 0.01, "run.strain": 0.01},
                                    "vary": {k: list(v)[:2] for k, v in sweep.vary}})
    asm_rs.sweep(short, out=d / "runs" / "quick_2d", processes=1)
    return d


@pytest.mark.parametrize("n", range(len(BLOCKS)))
def test_readme_recipe_runs(n, scratch, monkeypatch):
    code = BLOCKS[n]
    if "SLURMCluster" in code:
        compile(code, f"README block {n}", "exec")
        return
    monkeypatch.chdir(scratch)
    (scratch / "examples").exists() or os.symlink(ROOT / "examples", scratch / "examples")
    exec(compile(code, f"README block {n}", "exec"), {})
