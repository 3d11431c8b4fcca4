"""A normal (non-editable) install carries the shipped checkpoints: build a wheel of the working tree,
install it into a fresh virtual environment and load every pretrained model from there.

Offline: ``pip wheel --no-build-isolation --no-index`` builds with this environment's setuptools and
wheel (build isolation would fetch them from an index). The fresh venv gets no pip and no packages of
its own; a ``.pth`` file makes this environment's site-packages importable in it. A plain path line in
a ``.pth`` file only extends ``sys.path``: the ``.pth`` files of the directory it names are not
processed, so this environment's editable install of torchrl_swb (a meta-path finder installed by
``__editable__.torchrl_swb-*.pth``) is absent there, and ``torchrl_swb`` can come only from the wheel.
About 20-35 s on 2 shared CPU cores (the build, the install and loading the eight files).
"""
import configparser
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from torchrl_swb.pretrained import PRETRAINED, list_pretrained

ROOT = Path(__file__).resolve().parents[1]


def _build_inputs() -> list[str]:
    """What the build reads: the package folders (torchrl_swb and setup.cfg's package_dir targets,
    e.g. envs, checkpoints) and the top-level files (setup.cfg, pyproject.toml, README.md, LICENSE)."""
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    mapped = [ln.split("=", 1)[1].strip() for ln in cfg["options"].get("package_dir", "").splitlines() if "=" in ln]
    return ["torchrl_swb", *mapped, *sorted(p.name for p in ROOT.iterdir() if p.is_file())]


ENV = {**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
       "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PYTHONNOUSERSITE": "1"}

#: run by the fresh venv's python from a directory outside the repository (argv[1]: the venv)
CHECK = r"""
import json, sys
from pathlib import Path
venv = Path(sys.argv[1]).resolve()
editable = [f.__module__ for f in sys.meta_path if getattr(f, "__module__", "").startswith("__editable__")]
import gymnasium
import torchrl_swb
from torchrl_swb import AESMCWorldModel, SWBWorldModel, checkpoint_path, list_pretrained
from torchrl_swb.baselines.aesmc import load_probe
from torchrl_swb.pretrained import PRETRAINED
inside = lambda p: Path(p).resolve().is_relative_to(venv)
loaded = {}
for name in list_pretrained():
    loaded[name] = [inside(checkpoint_path(name)), SWBWorldModel.from_pretrained(name).config.num_files]
for name, p in PRETRAINED.items():  # the baselines and their probes
    if p.kind == "AESMC":
        loaded[name] = [inside(checkpoint_path(name)), AESMCWorldModel.load(checkpoint_path(name)).config.latent_dim]
    elif p.kind == "probe":
        loaded[name] = [inside(checkpoint_path(name)), load_probe(checkpoint_path(name)).num_objects]
    elif p.kind == "reward":
        from torchrl_swb.reward import load_reward_head
        loaded[name] = [inside(checkpoint_path(name)), load_reward_head(checkpoint_path(name))[0].num_actions]
obs, _ = gymnasium.make("swb/BranchingSprites-NoSpawn2-v0").reset(seed=0)
print(json.dumps({"file": torchrl_swb.__file__, "inside": inside(torchrl_swb.__file__), "editable": editable,
                  "loaded": loaded, "kinds": sorted({p.kind for p in PRETRAINED.values()}),
                  "obs": list(obs.shape)}))
"""


def _run(cmd, *, timeout, cwd):
    res = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=ENV)
    assert res.returncode == 0, f"{cmd}\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(wheel, venv, run cwd): the working tree's wheel, installed into a fresh venv."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # a copy of the build inputs: the build writes build/ and *.egg-info beside them
    src.mkdir()
    for name in _build_inputs():
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(ROOT / name, src / name)
    _run([sys.executable, "-m", "pip", "wheel", src, "--no-deps", "--no-build-isolation", "--no-index", "-q",
          "-w", tmp / "dist"], timeout=300, cwd=tmp)
    (wheel,) = (tmp / "dist").glob("torchrl_swb-*.whl")
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], timeout=120, cwd=tmp)
    python = venv / "bin" / "python"
    site = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], timeout=60, cwd=tmp).strip())
    (site / "_torchrl_swb_test_deps.pth").write_text(sysconfig.get_path("purelib") + "\n")  # this env's packages
    _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "-q", wheel],
         timeout=300, cwd=tmp)
    cwd = tmp / "elsewhere"
    cwd.mkdir()
    return wheel, venv, cwd


def test_the_wheel_holds_every_shipped_checkpoint(installed):
    wheel, _, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in PRETRAINED:
        assert f"torchrl_swb/checkpoints/{name}.pt" in names, name
    assert "torchrl_swb/checkpoints/__init__.py" in names and "torchrl_swb/envs/__init__.py" in names


def test_the_installed_wheel_loads_every_pretrained_model(installed):
    _, venv, cwd = installed
    # the check of the editable finder is not vacuous: this environment has it
    here = _run([sys.executable, "-c", "import sys, torchrl_swb; print([f.__module__ for f in sys.meta_path])"],
                timeout=120, cwd=cwd)
    assert "__editable__" in here
    out = json.loads(_run([venv / "bin" / "python", "-c", CHECK, venv], timeout=300, cwd=cwd).strip().split("\n")[-1])
    assert out["inside"], out["file"]  # torchrl_swb is the wheel's, not the repository's
    assert out["editable"] == []
    assert list(out["loaded"]) == list_pretrained() + [n for n, p in PRETRAINED.items() if p.kind != "SWB"]
    assert {"aesmc_sprites", "aesmc_maze_probe", "aesmc_foodchase"} <= set(out["loaded"])
    assert all(inside for inside, _ in out["loaded"].values()), out["loaded"]  # every file from the venv
    assert out["loaded"]["branching_sprites"][1] == 4 and out["loaded"]["aesmc_sprites_probe"][1] == 2
    assert out["kinds"] == ["AESMC", "SWB", "probe", "reward"] and out["obs"] == [64, 64, 3]
    assert out["loaded"]["maze_swb_reward"][1] == 5  # the maze's actions
    table = _run([venv / "bin" / "python", "-m", "torchrl_swb.pretrained"], timeout=300, cwd=cwd)
    assert len(table.strip().split("\n")) == 2 + len(PRETRAINED) and "| maze | SWB | maze | 64 x 64 | 8 | 5 |" in table
