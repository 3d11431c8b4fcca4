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


def test_pretrain_curve_reads_a_history_and_finds_the_time_to_quality(tmp_path):
    """Bars 1-3 first hold at the second evaluation (6 min), all four never."""
    good = {"visible_position_error": 0.05, "reattachment_rate": 0.9, "false_files_per_step": 0.05,
            "imagination_hit_rate": 0.3}
    bad = dict(good, false_files_per_step=0.5)
    rows = [{"iteration": 10, "phase": "space", "objective": -5.0, "wall_s": 60.0},
            {"iteration": 20, "phase": "elbo", "objective": -4.0, "wall_s": 180.0, "heldout": bad},
            {"iteration": 30, "phase": "elbo", "objective": -3.0, "wall_s": 360.0, "heldout": good}]
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "history.json").write_text(json.dumps(rows))
    out = tmp_path / "curve.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "pretrain_curve.py"), str(tmp_path / "run"),
                          "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-4000:]
    result = json.loads(out.read_text())
    assert result["minutes_to_bars_1_3"] == 6.0 and result["minutes_to_all_bars"] is None
    assert [r["iteration"] for r in result["heldout"]] == [20, 30] and len(result["elbo"]) == 2
    assert out.with_suffix(".png").exists()


@pytest.mark.parametrize("script", ["tracking.py", "mot.py", "spawn.py", "ablation.py"])
def test_belief_benchmarks_quick(script, tmp_path):
    """Each belief benchmark runs on a tiny model and writes finite figures for its rows."""
    import math

    from torchrl_swb.config import SWBConfig
    from torchrl_swb.model import SWBWorldModel

    ckpt = SWBWorldModel(SWBConfig.tiny()).save(tmp_path / "tiny.pt")
    out = tmp_path / "result.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--quick", "--swb", str(ckpt),
                          "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    result = json.loads(out.read_text())
    assert result["settings"]["quick"] is True and result["rows"]
    first = next(iter(result["rows"].values()))
    if script == "tracking.py":
        ll = first["tracking"]["position_log_lik"]
        assert math.isfinite(ll) and len(first["generation"]["position_log_lik_per_step"]) == 12
    elif script == "mot.py":
        assert result["rows"]["SWB K=1"]["normalised"]["num_switches"] in (1.0, None)
    elif script == "spawn.py":
        assert len(first["id_count_error_per_step"]) == 12 and math.isfinite(first["id_count_error"])
    else:
        assert math.isfinite(result["rows"]["SWB"]["tracking/position_log_lik"])
    if script != "ablation.py":
        assert out.with_suffix(".png").exists()


def test_collector_speed_quick(tmp_path):
    out = tmp_path / "cs.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "collector_speed.py"), "--quick", "--threads", "1",
                          "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    result = json.loads(out.read_text())
    assert set(result["frames_per_s"]) == {"pixels", "SWB", "SWB batched", "AESMC"}
    assert all(len(v["runs"]) == 2 and v["median"] > 0 for v in result["frames_per_s"].values())
    assert result["ratio_to_pixels"]["pixels"] == 1.0


def test_rl_benchmark_quick_runs_the_grid_and_resumes(tmp_path):
    cmd = [sys.executable, str(ROOT / "benchmarks" / "rl.py"), "--quick", "--rows", "oracle", "swb", "--runs",
           str(tmp_path / "runs"), "--keep", str(tmp_path / "kept"), "--out", str(tmp_path / "rl.json")]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:] + res.stdout[-2000:]
    result = json.loads((tmp_path / "rl.json").read_text())
    assert [r["status"] for r in result["runs"]] == ["ran"] * 8
    assert set(result["curves"]) == {f"{row} ({kind} observable)" for row in ("oracle", "SWB K=3")
                                     for kind in ("partially", "fully")}
    # the computed rows: the greedy ceiling never loses reward; both on the same evaluation episodes
    assert result["computed"]["greedy-oracle"]["mean"] >= 0 and result["computed"]["random"]["episodes"] == 4
    # ... and the posterior ceiling (what the frames allow) never above it, on the same episodes
    c = result["computed"]
    assert c["greedy-posterior"]["episodes"] == 4 and c["greedy-posterior"]["mean"] <= c["greedy-oracle"]["mean"] + 1e-6
    # every trained row ran on its belief cache (recorded once, under the runs folder in --quick)
    assert all(any(c.startswith("env.cache=") for c in cmd) for cmd in result["settings"]["commands"].values())
    assert sorted(p.name for p in (tmp_path / "runs" / "cache").iterdir()) == [
        "tiny_random_K3_full", "tiny_random_K3_partial", "truth_full", "truth_partial"]
    assert all(c["seeds"] == 2 and c["frames"][-1] == 40 for c in result["curves"].values())
    # training episodes binned per test interval, one curve per row as for the evaluations
    assert set(result["train_curves"]) == set(result["curves"])
    assert all(c["seeds"] == 2 and c["frames"] == [20, 40] for c in result["train_curves"].values())
    assert len(list((tmp_path / "kept").glob("*.json"))) == 8
    # a fresh clone has the kept summaries but no run folders: nothing reruns, the curves are the same
    cmd[cmd.index("--runs") + 1] = str(tmp_path / "fresh_runs")
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0
    assert json.loads((tmp_path / "rl.json").read_text())["curves"] == result["curves"]
    assert [r["status"] for r in json.loads((tmp_path / "rl.json").read_text())["runs"]] == ["done before"] * 8
    assert (tmp_path / "rl.png").exists()
    # a kept summary of another frame budget is neither reused nor plotted: that run runs again
    other = sorted((tmp_path / "kept").glob("*.json"))[0]
    other.write_text(json.dumps({**json.loads(other.read_text()), "frames": 999}))
    third = subprocess.run(cmd + ["--reverse"], capture_output=True, text=True, timeout=600)  # from the grid's end
    assert third.returncode == 0
    statuses = {r["name"].replace("/", "__") + ".json": r["status"] for r in json.loads((tmp_path / "rl.json").read_text())["runs"]}
    assert statuses.pop(other.name) == "ran" and set(statuses.values()) == {"done before"}
    assert json.loads(other.read_text())["frames"] == 40
    # killed after its last checkpoint (kept summary lost, run folder left): it goes on from the checkpoint
    assert "__full__" in other.name
    other.unlink()
    fourth = subprocess.run(cmd + ["--observability", "full"], capture_output=True, text=True, timeout=600)
    assert fourth.returncode == 0, fourth.stderr[-3000:]
    partial_grid = json.loads((tmp_path / "rl.json").read_text())
    # --observability: that part only
    assert set(partial_grid["curves"]) == {"SWB K=3 (fully observable)", "oracle (fully observable)"}
    assert sorted(r["status"] for r in partial_grid["runs"]) == ["done before"] * 3 + ["ran"]
    log = (tmp_path / "fresh_runs" / other.stem.replace("__", "/") / "stdout.log").read_text()
    assert "resumed at 40 frames" in log
    assert json.loads(other.read_text())["frames"] == 40
    # --gather runs nothing: a kept run is plotted, a removed one is listed as missing
    other.unlink()
    gathered = subprocess.run(cmd + ["--gather"], capture_output=True, text=True, timeout=600)
    assert gathered.returncode == 0, gathered.stderr[-3000:]
    assert "1 of 8 runs not kept yet" in gathered.stdout
    statuses = {r["name"]: r["status"] for r in json.loads((tmp_path / "rl.json").read_text())["runs"]}
    assert statuses.pop(other.stem.replace("__", "/")) == "missing" and set(statuses.values()) == {"kept"}
    assert not other.exists()
    assert json.loads((tmp_path / "rl.json").read_text())["curves"]["SWB K=3 (fully observable)"]["seeds"] == 1


def test_appearance_benchmark_smoke(tmp_path):
    """benchmarks/appearance.py --quick on a tiny model: figures in [0, 1] with their counts, and
    the frame oracle (the snapping rule against the frames' own colours) at 1 on the sprites."""
    from torchrl_swb.config import SWBConfig
    from torchrl_swb.model import SWBWorldModel

    ckpt = SWBWorldModel(SWBConfig.tiny(image_size=64)).save(tmp_path / "tiny.pt")
    out = tmp_path / "appearance.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "appearance.py"), "--quick", "--world", "sprites",
                          "--checkpoint", str(ckpt), "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    s = json.loads(out.read_text())["sprites"]
    assert s["num_visible_object_steps"] > 0 and 0 <= s["visible_colour_match"] <= 1
    assert s["frame_colour_match"] == 1.0


def test_rl_benchmark_ppo_table_quick(tmp_path):
    """--algo ppo: the oracle row trained by examples/ppo.py with PPO_TUNED; no lstm row (A2C's recipe)."""
    cmd = [sys.executable, str(ROOT / "benchmarks" / "rl.py"), "--quick", "--algo", "ppo", "--rows", "oracle", "lstm",
           "--observability", "partial", "--runs", str(tmp_path / "runs"), "--keep", str(tmp_path / "kept"),
           "--out", str(tmp_path / "rl.json")]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:] + res.stdout[-2000:]
    result = json.loads((tmp_path / "rl.json").read_text())
    assert [r["status"] for r in result["runs"]] == ["ran"] * 2
    assert result["settings"]["algo"] == "ppo" and "loss.mini_batch_size" in result["settings"]["ppo"]
    commands = result["settings"]["commands"]
    assert set(commands) == {"oracle/partial/seed0", "oracle/partial/seed1"}
    assert all(Path(c[1]).name == "ppo.py" for c in commands.values())
    assert set(result["curves"]) == {"oracle (partially observable)"}


def test_rl_probe_quick(tmp_path):
    """benchmarks/rl_probe.py --quick: the probe on the true state and on a tiny model's belief; the
    greedy ceiling bounds what acting on any probe collects."""
    out = tmp_path / "rl_probe.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "rl_probe.py"), "--quick", "--observability",
                          "partial", "--cache-dir", str(tmp_path / "cache"), "--out", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    rows = json.loads(out.read_text())["rows"]
    assert set(rows) == {"oracle (partially observable)", "SWB K=2 (partially observable)"}
    for r in rows.values():
        assert r["argmax_reward"] <= r["greedy_ceiling"] + 1e-6 and r["test_episodes"] == 2
        assert r["greedy_posterior"] <= r["greedy_ceiling"] + 1e-6


def test_planning_benchmark_quick_runs_every_row_and_resumes(tmp_path):
    """benchmarks/planning.py --quick: every row of Table 1 on the maze with tiny untrained models; a
    rerun into the same folder runs nothing again (each episode is one line per row)."""
    cmd = [sys.executable, str(ROOT / "benchmarks" / "planning.py"), "--quick", "--world", "maze",
           "--out-dir", str(tmp_path / "runs"), "--out", str(tmp_path / "planning.json")]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    result = json.loads((tmp_path / "planning.json").read_text())
    rows = result["worlds"]["maze"]["rows"]
    assert len(rows) == 13 and {"random", "true_rs", "true_mcts", "swb_K30_mcts", "aesmc_K10_rs"} <= set(rows)
    assert all(r["episodes"] == 2 and 1 <= r["steps"] <= 6 for r in rows.values())
    assert result["worlds"]["maze"]["reward_heads"]["swb"]["test_transitions"] > 0
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and " seed " not in again.stdout  # nothing left to run
    assert (tmp_path / "planning.png").exists()


def test_reasoning_benchmark_quick(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "reasoning.py"), "--quick", "--out",
                          str(tmp_path / "reasoning.json")], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    rows = json.loads((tmp_path / "reasoning.json").read_text())["rows"]
    assert set(rows) == {"truth", "swb_K1", "swb_K2", "aesmc_K1", "aesmc_K2"}
    assert all(0 <= r["accuracy"] <= 1 for r in rows.values())


def test_reasoning_benchmark_runs_one_kind_and_merges(tmp_path):
    """--kinds runs one world model's rows; --merge joins two runs and refuses other settings."""
    script = [sys.executable, str(ROOT / "benchmarks" / "reasoning.py")]
    for kind in ("swb", "aesmc"):
        res = subprocess.run(script + ["--quick", "--kinds", kind, "--out", str(tmp_path / f"{kind}.json")],
                             capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-3000:]
    assert set(json.loads((tmp_path / "aesmc.json").read_text())["rows"]) == {"truth", "aesmc_K1", "aesmc_K2"}
    res = subprocess.run(script + ["--merge", str(tmp_path / "swb.json"), str(tmp_path / "aesmc.json"), "--out",
                                   str(tmp_path / "all.json")], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    rows = json.loads((tmp_path / "all.json").read_text())["rows"]
    assert set(rows) == {"truth", "swb_K1", "swb_K2", "aesmc_K1", "aesmc_K2"}
    other = json.loads((tmp_path / "aesmc.json").read_text())
    other["seeds"] = 7
    (tmp_path / "other.json").write_text(json.dumps(other))
    res = subprocess.run(script + ["--merge", str(tmp_path / "swb.json"), str(tmp_path / "other.json"), "--out",
                                   str(tmp_path / "bad.json")], capture_output=True, text=True, timeout=600)
    assert res.returncode != 0 and "other settings" in res.stderr


def test_scaling_benchmark_quick(tmp_path):
    """benchmarks/scaling.py --quick: pretraining on 1 and 2 torchrun ranks (tiny model), collection
    with 1 and 2 collector workers, and the projection, whose speedups follow its stated model."""
    out = tmp_path / "scaling.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "scaling.py"), "--quick", "--out", str(out)],
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    result = json.loads(out.read_text())
    table = result["pretraining"]
    assert set(table) == {"1x1", "1x2", "2x1"}
    assert all(row["step_s"] > 0 and row["sequences_per_s"] > 0 for row in table.values())
    assert table["2x1"]["allreduce_s"] > 0 and table["1x1"]["allreduce_s"] is None
    rows = result["collection"]
    assert rows["1"]["frames_per_s"] > 0 and rows["2"]["frames_per_s"] > 0
    for proj in result["projection"].values():
        t1, bw = proj["t1_s"], proj["bandwidth_Bps"]
        assert proj["speedup"]["1"] == pytest.approx(1.0)
        for P, s in proj["speedup"].items():
            comm = 2 * (int(P) - 1) / int(P) * table["1x1"]["param_bytes"] / bw
            assert s == pytest.approx(int(P) * t1 / (t1 + comm), rel=1e-9) and s <= int(P)


def test_planning_benchmark_without_episodes_keeps_the_table(tmp_path):
    """--episodes 0 (e.g. to fit the reward heads alone) runs nothing to tabulate: the results json
    is not rewritten from the empty runs folder."""
    out = tmp_path / "planning.json"
    out.write_text('{"kept": true}')
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "planning.py"), "--world", "maze", "--rows", "random",
                          "--episodes", "0", "--out-dir", str(tmp_path / "runs"), "--out", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-4000:]
    assert "is not written" in res.stdout and json.loads(out.read_text()) == {"kept": True}


@pytest.mark.parametrize("extra, message", [
    (["--swb", "no_such_model"], "--swb must be one of"),
    (["--swb", "maze_motion", "--world", "all"], "--swb needs one --world"),
])
def test_planning_benchmark_refuses_a_bad_swb_model_before_any_work(tmp_path, extra, message):
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "planning.py"), *extra, "--out-dir", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and message in res.stderr, res.stderr[-2000:]
    assert not any(tmp_path.iterdir())


def test_planning_benchmark_into_another_out_dir_leaves_the_shipped_table_alone(tmp_path):
    """Without --out, a run into its own --out-dir writes OUT_DIR/planning.json, not the results table."""
    table = ROOT / "benchmarks" / "results" / "planning.json"
    before = table.read_bytes()
    runs = tmp_path / "runs"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "planning.py"), "--quick", "--world", "maze",
                          "--rows", "random", "--out-dir", str(runs)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads((runs / "planning.json").read_text())["worlds"]["maze"]["rows"]["random"]["episodes"] == 2
    assert (runs / "planning.png").exists() and table.read_bytes() == before
