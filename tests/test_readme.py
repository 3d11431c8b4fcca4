"""The README's "Use it in your own TorchRL script" block runs verbatim, and its A2C steps train the agent."""
import runpy
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MARKER = "<!-- own-torchrl-script -->"


def readme_block() -> str:
    text = (ROOT / "README.md").read_text()
    assert MARKER in text, f"README.md lost the {MARKER} marker before its own-script block"
    return text.split(MARKER, 1)[1].split("```python\n", 1)[1].split("```", 1)[0]


def test_own_script_block_is_short():
    code = [ln for ln in readme_block().splitlines() if ln.strip() and not ln.startswith(("import ", "from "))]
    assert len(code) <= 16, f"the README's own-script block grew to {len(code)} lines besides imports"


def test_own_script_block_runs(tmp_path):
    script = tmp_path / "own_script.py"
    script.write_text(readme_block())
    run = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    lines = [ln for ln in run.stdout.splitlines() if ln.startswith("torch.Size")]
    assert len(lines) == 2, run.stdout  # total_frames / frames_per_batch batches
    assert all(ln.startswith("torch.Size([50, 10, 4, 2])") for ln in lines), run.stdout
    rewards = [float(ln.rsplit(")", 1)[1].split("#")[0]) for ln in lines]
    assert all(abs(r) < 1e6 for r in rewards)


def test_own_script_block_updates_every_agent_parameter(tmp_path):
    """Run in-process: Adam holds a state for a parameter only after a step that gave it a gradient,
    and the world model stays frozen (no gradient reaches it)."""
    script = tmp_path / "own_script.py"
    script.write_text(readme_block())
    ns = runpy.run_path(str(script), run_name="__main__")
    group = ns["optim"].param_groups[0]["params"]
    assert len(group) > 10 and all(p in ns["optim"].state for p in group)
    assert all(p.grad is None for p in ns["model"].parameters())
