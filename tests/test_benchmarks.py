"""Every benchmark script runs in its --quick mode and writes its JSON."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("script", ["envs.py"])
def test_benchmark_quick(script, tmp_path):
    out = tmp_path / "result.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--quick", "--out", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    result = json.loads(out.read_text())
    assert result["settings"]["quick"] is True
    speeds = result["gym_steps_per_s"]
    assert speeds and all(v["median"] > 0 for v in speeds.values())


def test_tracking_quick_benchmark_smoke(tmp_path):
    from torchrl_swb.config import SWBConfig
    from torchrl_swb.model import SWBWorldModel

    ckpt = SWBWorldModel(SWBConfig.tiny()).save(tmp_path / "tiny.pt")
    out = tmp_path / "tracking.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tracking_quick.py"), "--quick",
                          "--checkpoint", str(ckpt), "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    result = json.loads(out.read_text())
    assert set(result["by_K"]) == {"10", "1"}
    assert 0 <= result["by_K"]["10"]["visible_position_error"] <= 0.3  # bounded by max_distance
