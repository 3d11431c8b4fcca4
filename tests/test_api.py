"""The flat public API (torchrl_swb/__init__.py): lazy, complete, and the same objects as the submodules';
and the registry of shipped checkpoints (torchrl_swb/pretrained.py) against the files in checkpoints/."""
import importlib
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import torchrl_swb
from torchrl_swb.external import EXAMPLE_ENVS
from torchrl_swb import pretrained

ROOT = Path(__file__).resolve().parents[1]
#: names a user imports from the top level in README.md and examples/ (the map may hold more)
REQUIRED = {"SWBConfig", "FilterConfig", "SWBWorldModel", "SWBTransform", "BeliefEncoder", "make_torchrl_env",
            "AESMCWorldModel", "AESMCConfig", "keys", "list_pretrained", "envs", "__version__"}


def test_all_holds_the_required_names_and_every_lazy_one():
    assert REQUIRED <= set(torchrl_swb.__all__)
    assert set(torchrl_swb._LAZY) | {"envs", "__version__"} == set(torchrl_swb.__all__)
    assert len(torchrl_swb.__all__) == len(set(torchrl_swb.__all__))


@pytest.mark.parametrize("name", sorted(torchrl_swb._LAZY))
def test_every_lazy_name_is_the_submodules_object(name):
    module = importlib.import_module(f"torchrl_swb.{torchrl_swb._LAZY[name]}")
    expected = module if module.__name__.rsplit(".", 1)[-1] == name else getattr(module, name)
    assert getattr(torchrl_swb, name) is expected
    assert getattr(torchrl_swb, name) is expected  # cached: the same object again
    namespace = {}
    exec(f"from torchrl_swb import {name} as got", namespace)
    assert namespace["got"] is expected


def test_the_eager_names():
    assert torchrl_swb.envs is importlib.import_module("torchrl_swb.envs")
    assert torchrl_swb.__version__ == "0.1.0"


def test_dir_lists_the_public_names():
    assert set(torchrl_swb.__all__) <= set(dir(torchrl_swb))


def test_an_unknown_name_raises_attribute_error_naming_it():
    with pytest.raises(AttributeError, match="no_such_name"):
        torchrl_swb.no_such_name  # noqa: B018
    assert not hasattr(torchrl_swb, "SWBWorldModelX")
    with pytest.raises(ImportError, match="no_such_name"):
        exec("from torchrl_swb import no_such_name", {})


def test_import_is_light():
    """``import torchrl_swb`` registers the gymnasium ids but imports no model code (and no torch)."""
    lazy = sorted({f"torchrl_swb.{m}" for m in torchrl_swb._LAZY.values()} - {"torchrl_swb.envs"})
    code = ("import sys, gymnasium, torchrl_swb\n"
            "assert 'swb/BranchingSprites-NoSpawn2-v0' in gymnasium.registry\n"
            f"print(sorted(m for m in {lazy!r} + ['torch'] if m in sys.modules))\n"
            "torchrl_swb.SWBWorldModel\n"
            "print('torchrl_swb.model' in sys.modules)\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.split("\n")[:2] == ["[]", "True"], run.stdout  # nothing before first use; the model after


# ----------------------------------------------------------------------------------- pretrained ---
def test_the_registry_names_every_shipped_file_and_its_kind():
    files = sorted(p.stem for p in (ROOT / "checkpoints").glob("*.pt"))
    assert sorted(pretrained.PRETRAINED) == files
    formats = {"SWB": "torchrl_swb.SWBWorldModel", "AESMC": "torchrl_swb.AESMCWorldModel", "probe": "torchrl_swb.PositionProbe",
               "reward": "torchrl_swb.RewardHead"}
    for name, entry in pretrained.PRETRAINED.items():
        path = pretrained.checkpoint_path(name)
        assert path.name == f"{name}.pt" and path.is_file()
        assert torch.load(path, map_location="cpu", weights_only=True)["format"] == formats[entry.kind], name
        examples = {e["env"] for e in EXAMPLE_ENVS.values()}  # the worked examples of README "Your own env"
        assert entry.env_id in torchrl_swb.envs.ENV_IDS or entry.env_id in examples, name
    assert pretrained.list_pretrained() == [n for n, e in pretrained.PRETRAINED.items() if e.kind == "SWB"]
    assert pretrained.list_pretrained()[0] == "branching_sprites"


def test_an_unknown_checkpoint_name_lists_the_available_ones():
    with pytest.raises(ValueError, match="no pretrained checkpoint named 'nope'") as err:
        pretrained.checkpoint_path("nope")
    assert "'branching_sprites'" in str(err.value) and "'aesmc_sprites_probe'" in str(err.value)


def test_the_table_reads_the_files(capsys):
    pretrained.main()
    lines = capsys.readouterr().out.strip().split("\n")
    assert len(lines) == 2 + len(pretrained.PRETRAINED)
    rows = {r.split(" | ")[0].strip("| "): [c.strip() for c in r.strip("|").split("|")] for r in lines[2:]}
    assert rows["branching_sprites"] == ["branching_sprites", "SWB", "sprites", "64 x 64", "4", "0",
                                         "swb/BranchingSprites-NoSpawn2-v0", rows["branching_sprites"][-1]]
    assert rows["maze"][4:7] == ["8", "5", "swb/Maze-v0"]  # N and actions from the saved config
    assert float(rows["branching_sprites"][-1]) == pytest.approx(
        pretrained.checkpoint_path("branching_sprites").stat().st_size / 1e6, abs=0.05)
