"""The console scripts of setup.cfg (swb-track, swb-pretrain, ...): installed, and ``--help`` is
plain text naming the job (hydra's template replaced by each yaml's ``hydra.help.template``);
the example jobs install as the package ``torchrl_swb.examples`` with their yaml configs."""
import importlib.resources
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
JOBS = {"swb-track": "track", "swb-pretrain": "pretrain", "swb-record": "record", "swb-a2c": "a2c",
        "swb-ppo": "ppo", "swb-dvrl": "dvrl", "swb-plan": "plan"}


def script(name: str) -> str:
    path = Path(sys.executable).parent / name
    found = str(path) if path.exists() else shutil.which(name)
    if found is None:
        pytest.fail(f"console script {name} is not installed: reinstall the package (pip install -e .)")
    return found


def check_plain_help(name: str, text: str) -> None:
    assert text.startswith(f"{name}: "), text[:300]  # names the job first
    assert "${" not in text and "== Config ==" not in text and "Powered by Hydra" not in text, text
    assert "Options (KEY=VALUE" in text and "Examples:" in text and f"  {name}" in text


def test_every_console_script_prints_plain_help(tmp_path):
    """All seven at once (each imports torch and torchrl: seconds apiece), outside the repository."""
    procs = {name: subprocess.Popen([script(name), "--help"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    text=True, cwd=tmp_path) for name in JOBS}
    deadline = time.time() + 240
    for name, proc in procs.items():
        try:
            out, err = proc.communicate(timeout=max(1.0, deadline - time.time()))
        except subprocess.TimeoutExpired:
            for p in procs.values():
                p.kill()
            pytest.fail(f"{name} --help did not end within the timeout")
        assert proc.returncode == 0, err[-3000:]
        check_plain_help(name, out)


def test_help_of_the_script_file_shows_the_values_as_set(tmp_path):
    """``python examples/track.py --help`` (a file, as the docs run it) prints the same plain text;
    an override shows in it."""
    as_file = subprocess.run([sys.executable, str(ROOT / "examples" / "track.py"), "filter.num_particles=31", "--help"],
                             capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert as_file.returncode == 0, as_file.stderr[-3000:]
    check_plain_help("swb-track", as_file.stdout)
    assert "particles at test [31]" in as_file.stdout


def test_examples_install_as_a_package_with_their_configs():
    examples = importlib.resources.files("torchrl_swb.examples")
    for name in (*JOBS.values(), "pretrain_maze", "pretrain_foodchase"):
        assert (examples / f"{name}.yaml").is_file(), name
    from torchrl_swb.examples import a2c, dvrl, ppo, rl_common

    assert a2c.rl is ppo.rl is dvrl.rl is rl_common  # the package imports rl_common relatively
