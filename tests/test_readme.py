"""The README is a short manual whose python blocks run as written.

Every ```python block of README.md runs in its own subprocess (in a fresh folder, one torch thread)
under a timeout: the test fails when a block errors or does not finish, e.g. because it leaves a
``ParallelEnv``'s workers running. The "Use it in your own TorchRL script" block (marked
``<!-- own-torchrl-script -->``) is also checked for its output and, run in-process, for training the
agent while the world model stays frozen.
"""
import os
import re
import runpy
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_BYTES = 25 * 1024
OWN_SCRIPT_MARKER = "<!-- own-torchrl-script -->"
TIMEOUT_S = 300  # the own-script block (2 A2C updates over 100 filtered frames) is the slowest

_BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def python_blocks() -> list[tuple[str, str]]:
    """``(name, code)`` of every python block, named by the heading above it and its index."""
    text = README.read_text()
    blocks = []
    for i, m in enumerate(_BLOCK.finditer(text)):
        headings = re.findall(r"^#+ (.+)$", text[: m.start()], re.M)
        own = text[: m.start()].rstrip().endswith(OWN_SCRIPT_MARKER)
        name = "own-torchrl-script" if own else f"{i}-{re.sub(r'[^a-z0-9]+', '-', headings[-1].lower()).strip('-')}"
        blocks.append((name, m.group(1)))
    return blocks


BLOCKS = python_blocks()


def run_block(code: str, tmp_path: Path) -> subprocess.CompletedProcess:
    """Run ``code`` as a script in ``tmp_path``; fail (killing its whole process group) past the timeout."""
    script = tmp_path / "block.py"
    script.write_text(code)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, str(script)], cwd=tmp_path, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the block's own session: its env workers go too
        out, err = proc.communicate()
        pytest.fail(f"README block did not finish in {TIMEOUT_S} s (an env or collector left open?)\n"
                    f"stdout:\n{out[-2000:]}\nstderr:\n{err[-3000:]}")
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def own_script_block() -> str:
    blocks = [code for name, code in BLOCKS if name == "own-torchrl-script"]
    assert len(blocks) == 1, f"README.md must have one python block right after {OWN_SCRIPT_MARKER}"
    return blocks[0]


def test_readme_is_at_most_25_kib():
    size = len(README.read_bytes())
    assert size <= MAX_BYTES, f"README.md is {size} bytes, over {MAX_BYTES}: move detail to docs/experiments/"


def test_readme_starts_with_the_two_commands():
    first = README.read_text().split("```bash\n", 1)[1].split("```", 1)[0].splitlines()
    assert [ln.split()[:2] for ln in first] == [["make", "demo"], ["make", "test"]]


def test_blocks_that_spawn_workers_guard_main():
    for name, code in BLOCKS:
        if "ParallelEnv(" in code:
            assert 'if __name__ == "__main__":' in code, f"README block {name} starts a ParallelEnv without a main guard"


def test_own_script_block_is_short():
    code = [ln for ln in own_script_block().splitlines() if ln.strip() and not ln.startswith(("import ", "from "))]
    assert len(code) <= 16, f"the README's own-script block grew to {len(code)} lines besides imports"


@pytest.mark.parametrize("name,code", BLOCKS, ids=[name for name, _ in BLOCKS])
def test_block_runs(name, code, tmp_path):
    run = run_block(code, tmp_path)
    assert run.returncode == 0, f"README block {name} failed:\n{run.stderr[-3000:]}"
    if name == "own-torchrl-script":
        lines = [ln for ln in run.stdout.splitlines() if ln.startswith("torch.Size")]
        assert len(lines) == 2, run.stdout  # total_frames / frames_per_batch batches
        assert all(ln.startswith("torch.Size([50, 10, 4, 2])") for ln in lines), run.stdout
        rewards = [float(ln.rsplit(")", 1)[1].split("#")[0]) for ln in lines]
        assert all(abs(r) < 1e6 for r in rewards)


def test_own_script_block_updates_every_agent_parameter(tmp_path):
    """Run in-process: Adam holds a state for a parameter only after a step that gave it a gradient,
    and the world model stays frozen (no gradient reaches it)."""
    script = tmp_path / "own_script.py"
    script.write_text(own_script_block())
    ns = runpy.run_path(str(script), run_name="__main__")
    group = ns["optim"].param_groups[0]["params"]
    assert len(group) > 10 and all(p in ns["optim"].state for p in group)
    assert all(p.grad is None for p in ns["model"].parameters())
