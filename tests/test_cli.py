"""train.py, play.py and benchmark.py as a user runs them (issue: the three commands)."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import runpy
import signal
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
import torch

from dexloco import registry
from dexloco.cli import shipped_checkpoint
from dexloco.metrics import convergence_steps, read_progress
from tests.conftest import ROOT

SMALL = ["num_envs=8", "train.num_steps_per_env=8"]


def run(script: str, *args: str, timeout: int = 600, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / script), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def run_here(script: str, *args: str, capfd, monkeypatch) -> tuple[int, str, str]:
    """``script`` run as ``python script args`` would run it, but in this process, where the
    imports are already paid for (about 8 s a process on two cores): its exit status, stdout and
    stderr, read at the file descriptors, so that lines native code writes count too."""
    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(sys, "argv", [str(ROOT / script), *args])
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))  # play.py sets it; undone after
    capfd.readouterr()
    with pytest.raises(SystemExit) as done:
        runpy.run_path(str(ROOT / script), run_name="__main__")
    out, err = capfd.readouterr()
    return done.value.code, out, err


def output_into(tmp_path: Path, script: str) -> str:
    """The argument that sends ``script``'s output under ``tmp_path``, so a test sees anything it writes."""
    return f"log_root={tmp_path}" if script == "train.py" else f"out={tmp_path / 'x.json'}"


def tree(path: Path) -> set[str]:
    return {str(p.relative_to(path)) for p in path.rglob("*")} if path.exists() else set()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    logs = tmp_path_factory.mktemp("logs")
    res = run("train.py", "task=confined_hier", "max_iterations=2", f"log_root={logs}", *SMALL)
    assert res.returncode == 0, res.stderr[-2000:]
    run_dir = next((logs / "confined_hier").iterdir())
    return logs, run_dir, res.stdout


def test_train_writes_config_checkpoints_progress(trained):
    logs, run_dir, stdout = trained
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["task"] == "confined_hier" and cfg["env"]["num_envs"] == 8 and cfg["world_size"] == 1
    assert "sized for a GPU" not in stdout, "the CPU note is for the GPU-sized default num_envs only"
    assert (run_dir / "model_1.pt").is_file()
    assert any(p.name.startswith("events.out.tfevents") for p in run_dir.iterdir())
    rows = (run_dir / "progress.csv").read_text().strip().splitlines()
    assert len(rows) == 3 and rows[0].startswith("iteration,env_steps")
    assert "[train] it 2/2" in stdout and "ETA" in stdout and "steps/s" in stdout
    ckpt = torch.load(run_dir / "model_1.pt", weights_only=False)
    assert ckpt["infos"]["run_config"]["task"] == "confined_hier"
    assert not list(run_dir.glob(".*.tmp")), "no temporary files left behind"
    umask = os.umask(0)
    os.umask(umask)
    for name in ("config.json", "model_1.pt"):  # written atomically, yet as readable as a plain open()'s
        assert (run_dir / name).stat().st_mode & 0o777 == 0o666 & ~umask, name


def test_resume_continues(trained, tmp_path):
    _, run_dir, _ = trained
    # the run directory stands for its latest checkpoint, as legged_gym's load_run does
    res = run("train.py", "task=confined_hier", f"resume={run_dir}", "max_iterations=1",
              "num_envs=4", f"log_root={tmp_path}")
    assert res.returncode == 0, res.stderr[-2000:]
    assert "using its latest, model_1.pt" in res.stderr and f"resumed from {run_dir / 'model_1.pt'}" in res.stdout
    # every env starts at once on a resume: their first episodes are spread out, as legged_gym's
    assert "init_at_random_ep_len: every env starts at a random point" in res.stdout
    assert "init_at_random_ep_len" not in trained[2], "a fresh run starts its episodes together, as rsl-rl's default"
    new_dir = next((tmp_path / "confined_hier").iterdir())
    assert (new_dir / "model_2.pt").is_file(), sorted(p.name for p in new_dir.iterdir())
    cfg = json.loads((new_dir / "config.json").read_text())
    assert cfg["env"]["num_envs"] == 4 and cfg["train"]["num_steps_per_env"] == 8, "the saved config is reused"
    # two iterations of 8 envs x 8 steps, then one of 4 x 8: counted, not inferred from the iteration
    assert torch.load(new_dir / "model_2.pt", weights_only=False)["infos"]["env_steps"] == 2 * 64 + 32
    rows = [r.split(",") for r in (new_dir / "progress.csv").read_text().strip().splitlines()[1:]]
    assert [(int(r[0]), int(r[1])) for r in rows] == [(0, 64), (1, 128), (2, 160)], "the curve keeps its history"


def test_one_command_trains_the_same_weights_twice(trained, tmp_path):
    """``seed`` fixes the networks' initial weights, the action noise and the minibatch order
    as well as the env's draws: the fixture's command again gives its checkpoint bit for bit."""
    _, run_dir, _ = trained
    res = run("train.py", "task=confined_hier", "max_iterations=2", f"log_root={tmp_path}", *SMALL)
    assert res.returncode == 0, res.stderr[-2000:]
    first = torch.load(run_dir / "model_1.pt", weights_only=False)
    again = torch.load(next((tmp_path / "confined_hier").iterdir()) / "model_1.pt", weights_only=False)
    for net in ("actor_state_dict", "critic_state_dict"):
        assert first[net].keys() == again[net].keys()
        assert all(torch.equal(first[net][k], again[net][k]) for k in first[net]), net


def _saved_iterations(run_dir: Path) -> list[int]:
    return sorted(int(p.stem.split("_")[1]) for p in run_dir.glob("model_*.pt"))


def test_ctrl_c_stops_after_the_iteration_under_way_and_saves_it(tmp_path):
    proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), "task=confined_hier", "max_iterations=5000",
                             f"log_root={tmp_path}", *SMALL], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT)
    seen = []
    for line in proc.stdout:
        seen.append(line)
        if line.startswith("[train] it 3/"):
            proc.send_signal(signal.SIGINT)
            break
    out, err = proc.communicate(timeout=300)
    out = "".join(seen) + out
    assert proc.returncode == 130, err[-2000:]
    assert "Ctrl-C: stopping after this iteration" in out
    stopped = re.search(r"\[train\] Ctrl-C after iteration (\d+); saved model_(\d+)\.pt", out)
    assert stopped and int(stopped[2]) == int(stopped[1]) - 1 >= 2, out[-2000:]
    run_dir = next((tmp_path / "confined_hier").iterdir())
    last = int(stopped[2])
    assert _saved_iterations(run_dir)[-1] == last < 4999
    assert torch.load(run_dir / f"model_{last}.pt", weights_only=False)["iter"] == last
    rows = (run_dir / "progress.csv").read_text().splitlines()[1:]
    assert int(rows[-1].split(",")[0]) == last, "the saved iteration is the last one logged"


def test_max_minutes_ends_the_run_with_a_checkpoint(tmp_path):
    res = run("train.py", "task=confined_hier", "max_iterations=5000", "max_minutes=0.0001", f"log_root={tmp_path}",
              *SMALL)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "[train] max_minutes reached after iteration 1; saved model_0.pt" in res.stdout, res.stdout[-2000:]
    assert _saved_iterations(next((tmp_path / "confined_hier").iterdir())) == [0]


def test_runs_started_in_the_same_second_get_their_own_folders(tmp_path, monkeypatch):
    import train

    class SameSecond(datetime):
        @classmethod
        def now(cls, tz=None):
            return datetime(2026, 1, 1, 12, 0, 0)

    monkeypatch.setattr(train, "datetime", SameSecond)
    made = [train.make_run_dir(tmp_path, "confined_hier", "sweep") for _ in range(3)]
    assert [d.name for d in made] == ["2026-01-01_12-00-00_sweep", "2026-01-01_12-00-00_sweep-1",
                                      "2026-01-01_12-00-00_sweep-2"]
    assert all(d.is_dir() and not any(d.iterdir()) for d in made)


def test_compiled_training_saves_plain_checkpoints(tmp_path):
    """With torch.compile on, checkpoints still carry the plain modules' keys, so resume, play.py
    and benchmark.py load them without it."""
    res = run("train.py", "task=confined_hier", "max_iterations=1", f"log_root={tmp_path}",
              "train.torch_compile_mode=default", *SMALL)
    assert res.returncode == 0, res.stderr[-2000:]
    run_dir = next((tmp_path / "confined_hier").iterdir())
    assert json.loads((run_dir / "config.json").read_text())["train"]["torch_compile_mode"] == "default"
    saved = torch.load(run_dir / "model_0.pt", weights_only=False)
    keys = [*saved["actor_state_dict"], *saved["critic_state_dict"]]
    assert keys and not any("_orig_mod" in k for k in keys)


def test_goal_curriculum_survives_resume(tmp_path):
    res = run("train.py", "task=confined_e2e", "max_iterations=1", f"log_root={tmp_path / 'a'}", *SMALL)
    assert res.returncode == 0, res.stderr[-2000:]
    ckpt = next((tmp_path / "a" / "confined_e2e").iterdir()) / "model_0.pt"
    assert torch.load(ckpt, weights_only=False)["infos"]["curriculum"]["distance"].shape == (8,)
    res = run("train.py", "task=confined_e2e", f"resume={ckpt}", "max_iterations=1", "num_envs=4",
              f"log_root={tmp_path / 'b'}")
    assert res.returncode == 0, res.stderr[-2000:]
    assert "goal curriculum continued: mean distance 0.60 m" in res.stdout


def test_play_writes_figure_and_trajectory(trained, tmp_path):
    _, run_dir, _ = trained
    out = tmp_path / "play"
    res = run("play.py", f"checkpoint={run_dir / 'model_1.pt'}", "steps=30", f"out={out}", "level=medium",
              "video_size=96x64", "video_every=5")
    assert res.returncode == 0, res.stderr[-2000:]
    assert "Actor Model" not in res.stdout, "rsl-rl's network printout is training's, not a replay's"
    traj = np.load(out / "trajectory.npz")
    assert traj["qpos"].shape[1] == 19 and len(traj["qpos"]) >= 1
    assert (out / "path.png").stat().st_size > 10_000
    if "video skipped" in res.stdout:
        assert not (out / "rollout.gif").exists()
    else:
        from PIL import Image

        gif = Image.open(out / "rollout.gif")
        assert gif.size == (96, 64) and gif.n_frames == -(-len(traj["qpos"]) // 5)
        assert gif.info["duration"] == 100  # 5 policy steps of 20 ms: real time
    again = run("play.py", f"checkpoint={run_dir / 'model_1.pt'}", "steps=5", f"out={out}", "video=false")
    assert again.returncode == 0 and (tmp_path / "play-1" / "trajectory.npz").is_file(), "earlier output kept"


def test_export_onnx_matches_checkpoint(trained, tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx.reference import ReferenceEvaluator

    _, run_dir, _ = trained
    out = tmp_path / "export"
    res = run("play.py", f"checkpoint={run_dir / 'model_1.pt'}", "export=onnx", f"out={out}")
    assert res.returncode == 0, res.stderr[-2000:]
    layout = json.loads((out / "policy.json").read_text())
    assert layout["observation_dim"] == 249 and layout["groups"][3]["size"] == 110
    model = onnx.load(str(out / "policy.onnx"))
    obs = torch.randn(4, layout["observation_dim"])

    from dexloco import registry
    from dexloco.cli import load_checkpoint, make_policy

    ckpt, cfg = load_checkpoint(str(run_dir / "model_1.pt"))
    env = registry.make_env("confined_hier", cfg=cfg.env, device="cpu")
    policy, _ = make_policy(env, cfg, ckpt, "cpu")
    from tensordict import TensorDict
    expected = policy(TensorDict({"policy": obs, "critic": torch.zeros(4, 272)}, batch_size=[4])).detach().numpy()
    feed = {model.graph.input[0].name: obs.numpy()}
    got = ReferenceEvaluator(model).run(None, feed)[0]
    assert np.allclose(got, expected, atol=1e-4)


def test_benchmark_writes_three_levels(trained, tmp_path):
    _, run_dir, _ = trained
    out = tmp_path / "bench.json"
    res = run("benchmark.py", f"checkpoint={run_dir / 'model_1.pt'}", "envs_per_level=2", "trials=1", f"out={out}",
              "termination.episode_length_s=0.5", "actions=sample")
    assert res.returncode == 0, res.stderr[-2000:]
    data = json.loads(out.read_text())
    assert data["actions"] == "sample"
    assert {"task", "checkpoint", "device", "backend", "versions", "command", "levels"} <= set(data)
    assert set(data["levels"]) == {"easy", "medium", "hard"}
    for level in data["levels"].values():
        assert 0.0 <= level["success_rate"] <= 1.0 and level["trials"] == 2
        assert "mean_collisions" in level and "mean_time_s" in level and level["mean_progress_m"] > -1.0
        assert "mean_collisions_by_group" in level and "mean_collision_onsets" in level
        assert level["success_rate"] + level["fall_rate"] + level["timeout_rate"] == pytest.approx(1.0)
    assert out.with_suffix(".md").is_file() and out.with_suffix(".png").stat().st_size > 5_000
    md = out.with_suffix(".md").read_text()
    assert "hierarchical dexterity (paper) | 96.8 % | 51.5 % | 39.4 %" in md and "collision" in md.lower()
    assert data["backend"] in ("warp", "mujoco") and data["versions"]["mujoco"]
    assert f"{data['backend']} backend (python " in md
    assert "How the failed trials ended" in md
    assert data["env_overrides"] == {"termination.episode_length_s": "0.5"}
    assert "(ours, model_1.pt, termination.episode_length_s=0.5)" in md

    # tables= merges earlier results without running anything, and only results of the same trials
    other = dict(data, checkpoint="other/model_9.pt")
    (tmp_path / "other.json").write_text(json.dumps(other))
    merged = tmp_path / "tables.json"
    res = run("benchmark.py", f"tables={out},{tmp_path / 'other.json'}", f"out={merged}")
    assert res.returncode == 0, res.stderr[-2000:]
    rows = json.loads(merged.read_text())["results"]
    assert [r["checkpoint"] for r in rows] == [data["checkpoint"], "other/model_9.pt"]
    merged_md = merged.with_suffix(".md").read_text()
    assert merged_md.count("(ours, model_") == 3 * 2
    assert merged_md.count("hierarchical dexterity (paper) |") == 3  # once per table, not once per checkpoint
    (tmp_path / "other.json").write_text(json.dumps(dict(other, seed=5)))
    res = run("benchmark.py", f"tables={out},{tmp_path / 'other.json'}", f"out={tmp_path / 'mixed.json'}")
    assert res.returncode != 0 and "other seed" in res.stderr and not (tmp_path / "mixed.json").exists()
    res = run("benchmark.py", f"tables={out}", f"out={out}")
    assert res.returncode != 0 and "one of the tables= inputs" in res.stderr
    assert json.loads(out.read_text()) == data


def test_benchmark_reports_progress_within_a_long_rollout(tmp_path, monkeypatch, capsys):
    """A rollout that outlasts PROGRESS_EVERY_S says how far it has got; here every 50 steps, as the
    shipped policy walks for the whole 2 s episode on each of the three terrains."""
    import benchmark

    monkeypatch.setattr(benchmark, "PROGRESS_EVERY_S", -1.0)
    checkpoint = shipped_checkpoint("confined_hier")
    assert benchmark.main([f"checkpoint={checkpoint}", "envs_per_level=1", "trials=1", "device=cpu",
                           "termination.episode_length_s=2", f"out={tmp_path / 'b.json'}"]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "policy step" in ln]
    assert lines and lines[0].startswith(f"[benchmark] {checkpoint.name}: policy step 50/101, 0% of 3 trials ended, "
                                         "at most "), lines


def test_benchmark_frees_each_env_before_building_the_next(tmp_path, monkeypatch):
    """An env in a reference cycle (its own links back are weak, tests/test_weak_refs.py; a hook or
    object of someone else's may not be) is freed only by the cycle collector; left to itself, it
    may keep a used env's memory (GBs on a GPU) while the next is built."""
    import gc
    import weakref

    import benchmark
    from envs.confined import ConfinedEnv

    built, init = [], ConfinedEnv.__init__

    def tracked(self, *args, **kwargs):
        assert all(ref() is None for ref in built), "an env of an earlier chunk is still alive"
        built.append(weakref.ref(self))
        init(self, *args, **kwargs)
        self._cycle_stand_in = self  # a cycle through the env, as an object not ours may make

    monkeypatch.setattr(ConfinedEnv, "__init__", tracked)
    gc.disable()  # as in a large process, where full collections are rare
    try:
        assert benchmark.main([f"checkpoint={shipped_checkpoint('confined_hier')}", "envs_per_level=1", "trials=2",
                               "batch=2", "levels=easy,hard", "device=cpu", "termination.episode_length_s=0.2",
                               f"out={tmp_path / 'b.json'}"]) == 0
    finally:
        gc.enable()
    assert len(built) == 2, "one env per chunk of one terrain"


def test_benchmark_collision_breakdown_adds_up():
    """Per-group means over successful trials sum to the total; failed trials stay out of them."""
    from dexloco import metrics, report

    groups = np.array([[2, 1, 3, 10], [0, 0, 0, 0], [4, 3, 1, 0]], dtype=np.float32)
    trials = {"success": np.array([True, False, True]), "fell": np.zeros(3, dtype=bool), "collisions": groups.sum(1),
              "collisions_by_group": groups, "collision_onsets": np.array([3.0, 9.0, 1.0]),
              "time_s": np.array([4.0, 0.0, 6.0]), "progress_m": np.array([3.5, 0.2, 3.5]),
              "level": np.array(["easy", "easy", "easy"])}
    easy = metrics.summarise(trials)["easy"]
    assert easy["mean_collisions_by_group"] == {"trunk": 3.0, "hips": 2.0, "thighs": 2.0, "calves": 5.0}
    assert sum(easy["mean_collisions_by_group"].values()) == easy["mean_collisions"] == 12.0
    assert easy["mean_collision_onsets"] == 2.0
    md = report.collision_breakdown([{"task": "confined_hier", "levels": {"easy": easy}}])
    assert "| hierarchical dexterity | easy | 3.0 | 2.0 | 2.0 | 5.0 | 12.0 | 2.0 ± " in md
    assert report.collision_breakdown([{"task": "confined_hier", "levels": {"easy": {"mean_collisions": 1.0}}}]) == ""


def test_benchmark_failures_split_into_falls_and_time_outs():
    """A failed trial fell or ran out of time; the progress figure covers only the latter."""
    from dexloco import metrics, report

    trials = {"success": np.array([True, False, False, False]), "fell": np.array([False, True, False, False]),
              "collisions": np.zeros(4), "collisions_by_group": np.zeros((4, 4)), "collision_onsets": np.zeros(4),
              "time_s": np.ones(4), "progress_m": np.array([3.3, 0.4, 1.0, 2.0]), "level": np.array(["hard"] * 4)}
    hard = metrics.summarise(trials, trials_per_terrain=2)["hard"]
    assert (hard["fall_rate"], hard["timeout_rate"], hard["mean_progress_timed_out_m"]) == (0.25, 0.5, 1.5)
    assert hard["per_terrain"]["falls"] == [1, 0]
    md = report.failure_table([{"task": "confined_hier", "levels": {"hard": hard}}])
    assert "| hierarchical dexterity | hard | 75.0 % | 25.0 % | 50.0 % | 1.5 |" in md
    none_timed_out = metrics.summarise({k: v[:2] for k, v in trials.items()}, trials_per_terrain=2)["hard"]
    assert none_timed_out["timeout_rate"] == 0.0 and none_timed_out["mean_progress_timed_out_m"] is None
    assert report.failure_table([{"task": "confined_hier", "levels": {"hard": {"success_rate": 0.5}}}]) == ""


def test_benchmark_rows_of_several_checkpoints_stay_apart():
    """Checkpoints of one run benchmarked together: every table row and bar names its checkpoint,
    and the chart, like the tables, puts the paper's bars once, before the first of ours."""
    from dexloco import metrics, report

    level = {"trials": 10, "success_rate": 0.5, "mean_collisions": 3.0, "fall_rate": 0.1, "timeout_rate": 0.4,
             "mean_progress_timed_out_m": 1.0, "mean_collision_onsets": 1.0,
             "mean_collisions_by_group": dict.fromkeys(metrics.COLLISION_GROUPS, 0.75)}
    results = [{"task": "confined_hier", "checkpoint": f"/runs/x/model_{i}.pt", "levels": {"easy": dict(level)}}
               for i in (150, 300)]
    results[1]["levels"]["easy"]["success_rate"] = 0.8
    tables = (report.markdown(results), report.collision_breakdown(results), report.failure_table(results))
    for md in tables:
        assert "model_150.pt" in md and "model_300.pt" in md, md
    assert "| hierarchical dexterity (model_300.pt) | easy | 20.0 % |" in report.failure_table(results)
    levels, series = report.chart_series(results)
    assert levels == ["easy"]
    assert [label for label, _ in series] == ["hierarchical dexterity (paper)",
                                              "hierarchical dexterity (ours, model_150.pt)",
                                              "hierarchical dexterity (ours, model_300.pt)"]
    assert series[0][1] == [metrics.PAPER["confined_hier"]["success"]["easy"]]
    assert [values for _, values in series[1:]] == [[50.0], [80.0]]


def test_benchmark_names_same_named_checkpoints_of_several_runs_by_their_folders():
    """model_799.pt of three seeds' runs: each name grows by folders until it is its own, while a
    file name no other checkpoint shares stays short; the same checkpoint twice keeps one name."""
    from dexloco import report

    paths = ["/tmp/s1/confined_hier/run_a/model_799.pt", "/tmp/s2/confined_hier/run_a/model_799.pt",
             "/tmp/s3/confined_hier/run_b/model_799.pt", "/tmp/s3/confined_hier/run_b/model_750.pt",
             "/tmp/s3/confined_hier/run_b/model_750.pt"]
    names = report.checkpoint_names([{"checkpoint": p} for p in paths])
    assert names == ["s1/confined_hier/run_a/model_799.pt", "s2/confined_hier/run_a/model_799.pt",
                     "run_b/model_799.pt", "model_750.pt", "model_750.pt"]
    assert report.checkpoint_names([{"checkpoint": "model_1.pt"}, {}]) == ["model_1.pt", ""]


def test_benchmark_chart_gives_every_series_its_own_colour():
    """15 checkpoints of one run beside the paper's bars: the default cycle would repeat after 10."""
    from dexloco import report

    for n in (1, 10, 11, 16, 20, 21, 40):
        colors = report.series_colors(n)
        assert len(colors) == n and len(set(colors)) == n, n


def test_benchmark_standard_errors_resample_whole_terrains():
    """Trials of one terrain are correlated: the spread is that of 10 terrains, not 100 trials."""
    from dexloco import metrics, report

    won = np.repeat(np.arange(10) < 5, 10)  # 10 terrains x 10 trials, each terrain all or nothing
    n = len(won)
    trials = {"success": won, "fell": np.zeros(n, dtype=bool), "collisions": np.full(n, 7.0), "collisions_by_group": np.zeros((n, 4)),
              "collision_onsets": np.where(np.arange(n) < 10, 1.0, 3.0), "time_s": np.ones(n),
              "progress_m": np.ones(n), "level": np.array(["hard"] * n)}
    hard = metrics.summarise(trials, trials_per_terrain=10)["hard"]
    assert hard["terrains"] == 10 and hard["success_rate"] == 0.5
    assert hard["per_terrain"]["successes"] == [10] * 5 + [0] * 5 and hard["per_terrain"]["trials"] == [10] * 10
    assert hard["per_terrain"]["collisions"] == [70.0] * 5 + [0.0] * 5
    assert 0.12 < hard["success_rate_se"] < 0.2  # sqrt(0.25 / 10) = 0.16; as 100 iid trials it would be 0.05
    assert hard["mean_collisions_se"] == 0.0  # every success scraped the same
    assert hard["mean_collision_onsets_se"] > 0.0
    as_if_independent = metrics.summarise(trials)["hard"]
    assert as_if_independent["success_rate_se"] < 0.07
    md = report.markdown([{"task": "confined_hier", "checkpoint": "m.pt", "levels": {"hard": hard}}])
    assert f"| 50.0 ± {100 * hard['success_rate_se']:.1f} % |" in md and "| 7.0 ± 0.0 |" in md
    one = metrics.summarise({k: v[:10] for k, v in trials.items()}, trials_per_terrain=10)["hard"]
    assert one["success_rate_se"] is None, "one terrain has no spread to resample"


def test_benchmark_compare_pairs_the_same_terrains(tmp_path):
    """A checkpoint one success better on every terrain is better by exactly that: pairing terrains
    removes their spread, which the unpaired standard error keeps."""
    import benchmark
    from dexloco import report
    from dexloco.cli import UsageError
    from dexloco.metrics import paired_difference, summarise, terrain_se

    def result(name: str, wins_per_terrain: list[int], scrape: float) -> dict:
        won = np.concatenate([np.arange(10) < w for w in wins_per_terrain])
        n = len(won)
        trials = {"success": won, "fell": np.zeros(n, dtype=bool), "collisions": np.full(n, scrape),
                  "collisions_by_group": np.zeros((n, 4)), "collision_onsets": np.ones(n), "time_s": np.ones(n),
                  "progress_m": np.ones(n), "level": np.array(["hard"] * n)}
        return {"task": "confined_hier", "checkpoint": f"run/{name}", "env_overrides": {}, "envs_per_level": 10,
                "trials_per_terrain": 10, "seed": 0, "terrain": "eval seed 1000000",
                "levels": summarise(trials, trials_per_terrain=10)}

    base, new = result("a.pt", list(range(10)), 2.0), result("b.pt", list(range(1, 11)), 3.0)
    md = report.comparison([base, new])
    assert "| a.pt | hard | 45.0 % | 2.0 | 1.0 |" in md
    assert "| b.pt | hard | 55.0 % (+10.0 ± 0.0) | 3.0 (+1.0 ± 0.0) | 1.0 (+0.0 ± 0.0) |" in md
    per = [np.asarray(new["levels"]["hard"]["per_terrain"][k], float) for k in ("successes", "trials")]
    assert terrain_se(*per) > 0.05, "unpaired, the terrains' spread stays in"
    assert paired_difference((per[0], per[1]), (per[0], per[1])) == (0.0, 0.0)
    with pytest.raises(ValueError, match="do not pair"):
        paired_difference((per[0], per[1]), (per[0][:5], per[1][:5]))
    (tmp_path / "a.json").write_text(json.dumps(base))
    (tmp_path / "b.json").write_text(json.dumps(new))
    assert benchmark.main([f"compare={tmp_path / 'a.json'},{tmp_path / 'b.json'}", f"out={tmp_path / 'ab.md'}"]) == 0
    assert (tmp_path / "ab.md").read_text() == md
    with pytest.raises(UsageError, match="compare: cannot read /nonexistent/a.json"):
        benchmark.main([f"compare=/nonexistent/a.json,{tmp_path / 'b.json'}"])
    with pytest.raises(UsageError, match="needs a base and at least one result"):
        report.comparison([base])
    old = dict(new, levels={"hard": {k: v for k, v in new["levels"]["hard"].items() if k != "per_terrain"}})
    with pytest.raises(UsageError, match="holds no per-terrain sums for hard"):
        report.comparison([base, old])


@pytest.mark.parametrize("script,args,message", [
    ("train.py", ["task=confined_nope"], "unknown task 'confined_nope'"),
    ("train.py", ["task=confined_hier", "sim.nconmx=3"], "unknown config key 'sim.nconmx'"),
    ("train.py", ["task=confined_hier", "sim.nconmax=many"], "not a valid int"),
    ("train.py", ["task=confined_hier", "train.algorithm.learning_rte=1"],
     "unknown config key 'train.algorithm.learning_rte'; closest valid keys: train.algorithm.learning_rate"),
    ("train.py", ["task=confined_hier", "sim.backend=physx"],
     "config key 'sim.backend': 'physx' is not a valid value; choose one of 'auto', 'warp', 'mujoco'"),
    ("train.py", ["task=confined_hier", "train.algorithm.schedule=adaptve"],
     "'adaptve' is not a valid value; choose one of 'adaptive', 'fixed'"),
    ("train.py", ["task=confined_hier", "num_envs=8", "sim.decimation=0"],
     "confined_hier: sim.decimation must be >= 1"),
    ("train.py", ["task=confined_hier", "num_envs=8", 'terrain.levels={"eassy": 1}'], "unknown level 'eassy'"),
    ("train.py", ["task=confined_hier", "num_envs=8", "rewards.collision.func=nope"],
     "reward 'collision': unknown term 'nope'; known terms: action_rate,"),
    ("train.py", ["task=confined_hier", "num_envs=8", "planner.y=[]"], "planner.y is empty"),
    ("train.py", ["task=confined_hier", "resume=docs"], "directory docs holds no model_<it>.pt"),
    ("train.py", ["task=confined_hier", "max_iterations=two"], "max_iterations must be an integer"),
    ("train.py", ["task=confined_hier", "resume=/nonexistent/model.pt"], "checkpoint not found"),
    ("play.py", ["checkpoint=/nonexistent/model.pt"], "checkpoint not found"),
    ("benchmark.py", ["task=confined_nope"], "unknown task 'confined_nope'"),
    ("benchmark.py", ["levels=easy,extreme"], "levels must be a comma-separated subset of easy,medium,hard"),
    ("benchmark.py", [f"checkpoint={shipped_checkpoint('confined_hier')}", "task=confined_e2e,confined_param"],
     "was trained on 'confined_hier', not 'confined_e2e' or 'confined_param'"),
    ("play.py", ["task=confined_hierr"], "unknown task 'confined_hierr' (did you mean 'confined_hier'?)"),
    ("play.py", ["level=hardest"], "level must be one of easy, medium, hard, got 'hardest'"),
    ("play.py", ["video_size=640"], "video_size must be WIDTHxHEIGHT in pixels, each at least 16, e.g. 640x480"),
    ("play.py", ["video_every=0"], "video_every must be >= 1, got 0"),
    ("benchmark.py", ["tables="], "tables= needs at least one benchmark JSON"),
    ("benchmark.py", ["compare=a.json,b.json"], "compare writes Markdown: out must name a .md file"),
    ("benchmark.py", ["compare=a.json", "seed=1"], "compare= sets earlier results side by side and takes only out="),
    ("benchmark.py", ["checkpoint=model_1.pt", "actions=greedy"], "actions must be one of mean, sample"),
    ("benchmark.py", ["checkpoint=model_1.pt", "train.algorithm.gamma=0.9"], "train.algorithm.gamma has no effect here"),
    ("train.py", ["task=confined_hier", "num_envs=8", f"resume={shipped_checkpoint('confined_hier')}",
                  "train.actor.hidden_dims=[64,64]"], ".pt does not fit this config's networks"),
    ("play.py", [f"checkpoint={shipped_checkpoint('confined_hier')}", "observations.scan_x=[0.1,0.2]"],
     "the confined_hier checkpoint does not fit this config's networks (its observations or network sizes differ): "
     "size mismatch for obs_normalizer._mean"),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capfd, monkeypatch, script, args, message):
    before = tree(tmp_path)
    rc, _, err = run_here(script, *args, output_into(tmp_path, script), capfd=capfd, monkeypatch=monkeypatch)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], err[-1500:]
    assert tree(tmp_path) == before


def test_print_config_shows_the_resolved_run_and_writes_nothing(tmp_path, capfd, monkeypatch):
    rc, out, err = run_here("train.py", "task=confined_e2e", "num_envs=64", "rewards.collision.weight=-2.5",
                            "train.algorithm.learning_rate=3e-4", f"log_root={tmp_path}", "print_config=true",
                            capfd=capfd, monkeypatch=monkeypatch)
    assert rc == 0, err[-1500:]
    run = json.loads(out)
    assert run["task"] == "confined_e2e" and run["world_size"] == 1 and run["env"]["num_envs"] == 64
    assert run["env"]["rewards"]["collision"]["weight"] == -2.5
    assert run["train"]["algorithm"]["learning_rate"] == 3e-4
    task_default = registry.get("confined_e2e").env_cfg()
    assert run["env"]["rewards"]["goal"]["weight"] == task_default.rewards["goal"].weight
    assert run["env"]["curriculum"] == json.loads(json.dumps(dataclasses.asdict(task_default.curriculum)))
    assert not any(tmp_path.iterdir())
    # a resume trains on with the run config saved in its checkpoint, not with today's task defaults
    rc, out, err = run_here("train.py", "task=confined_hier", f"resume={shipped_checkpoint('confined_hier')}",
                            "print_config=true", capfd=capfd, monkeypatch=monkeypatch)
    assert rc == 0, err[-1500:]
    assert json.loads(out)["train"]["algorithm"]["desired_kl"] == 0.01
    assert registry.make_train_cfg("confined_hier")["algorithm"]["desired_kl"] == 0.02
    rc, _, err = run_here("train.py", "task=confined_e2e", "print_config=yes", capfd=capfd, monkeypatch=monkeypatch)
    assert rc == 2 and "print_config must be true or false, got 'yes'" in err
    rc, _, err = run_here("train.py", "task=confined_e2e", "init_at_random_ep_len=1", "print_config=true",
                          capfd=capfd, monkeypatch=monkeypatch)
    assert rc == 2 and "init_at_random_ep_len must be true or false, got '1'" in err


@pytest.mark.parametrize("script,args,message", [
    ("train.py", ["task=confined_hier", "num_envs=8", "rewards.collision.func=nope"], "unknown term 'nope'"),
    ("play.py", ["level=hardest"], "level must be one of easy, medium, hard"),
    ("benchmark.py", ["levels=easy,extreme"], "levels must be a comma-separated subset"),
])
def test_bad_input_ends_a_fresh_process_with_one_line(tmp_path, script, args, message):
    """The same, as a user meets it: a new process, whose first Warp start (the first case builds
    the env's planner) and imports could write lines of their own."""
    res = run(script, *args, output_into(tmp_path, script))
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr[-1500:]
    assert lines[0].startswith("error:") and message in lines[0], lines[0]
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("script,args,message", [
    ("train.py", ["task=confined_hier", "log_root={taken}/logs"], "log_root: cannot write {taken}/logs/confined_hier/"),
    ("play.py", ["out={taken}/play"], "out: cannot write {taken}/play: {taken} is a file, not a folder"),
    ("benchmark.py", ["out={taken}/b.json"], "out: cannot write {taken}/b.json: {taken} is a file, not a folder"),
    ("benchmark.py", ["compare=a.json,b.json", "out={taken}/c.md"], "out: cannot write {taken}/c.md"),
    ("benchmark.py", ["out={folder}"], "out: {folder} is a folder; name a file"),
])
def test_unwritable_outputs_stop_before_any_work(tmp_path, capfd, monkeypatch, script, args, message):
    """A path that cannot be written fails at once, not after the training or the rollouts."""
    taken, folder = tmp_path / "taken", tmp_path / "results.json"
    taken.write_text("a file where a folder is needed")
    folder.mkdir()
    before = tree(tmp_path)
    rc, _, err = run_here(script, *(a.format(taken=taken, folder=folder) for a in args), capfd=capfd,
                          monkeypatch=monkeypatch)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, err[-1500:]
    assert lines[0].startswith("error: ") and message.format(taken=taken, folder=folder) in lines[0], lines[0]
    assert tree(tmp_path) == before


@pytest.mark.parametrize("script,first_line", [("train.py", "Train a dexloco task"), ("play.py", "Replay a checkpoint"),
                                               ("benchmark.py", "The paper's evaluation")])
def test_help_prints_usage_and_runs_nothing(tmp_path, script, first_line):
    res = subprocess.run([sys.executable, str(ROOT / script), "task=confined_hier", "--help"], capture_output=True,
                         text=True, timeout=120, cwd=tmp_path)
    assert res.returncode == 0 and res.stdout.startswith(first_line), res.stderr[-1500:]
    assert f"python {script}" in res.stdout and "cfg/base.py" in res.stdout
    assert not any(tmp_path.iterdir()), "help writes nothing"


def test_corrupt_and_foreign_checkpoints(trained, tmp_path):
    _, run_dir, _ = trained
    torn = tmp_path / "torn.pt"
    torn.write_bytes((run_dir / "model_1.pt").read_bytes()[:5000])
    res = run("play.py", f"checkpoint={torn}")
    assert res.returncode != 0 and "cannot be read" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    res = run("benchmark.py", f"checkpoint={run_dir / 'model_1.pt'}", "levels=easy,extreme", f"out={tmp_path / 'b.json'}")
    assert res.returncode != 0 and "levels must be" in res.stderr and not (tmp_path / "b.json").exists()
    logs = tmp_path / "logs"
    res = run("train.py", "task=confined_e2e", f"resume={run_dir / 'model_1.pt'}", f"log_root={logs}")
    assert res.returncode != 0 and "trained on 'confined_hier'" in res.stderr
    assert not logs.exists()


def test_shipped_checkpoint_is_the_latest_numbered_model(tmp_path, monkeypatch):
    import dexloco.cli
    monkeypatch.setattr(dexloco.cli, "PRETRAINED", tmp_path)
    (tmp_path / "confined_hier").mkdir()
    for name in ("model_99.pt", "model_1200.pt", "model_best.pt", "model_300.pt.tmp", "other_5000.pt"):
        (tmp_path / "confined_hier" / name).touch()
    assert shipped_checkpoint("confined_hier") == tmp_path / "confined_hier" / "model_1200.pt"
    assert shipped_checkpoint("confined_e2e") is None


def test_convergence_rule():
    steps = np.arange(1, 101) * 1000.0
    success = np.concatenate([np.linspace(0, 0.9, 50), np.full(50, 0.9)])
    at = convergence_steps(steps, success, window=5, fraction=0.95)
    assert 45_000 <= at <= 55_000
    assert convergence_steps(steps, np.zeros(100)) is None
    # a resume spike (quick successes finishing first) early on does not count as convergence
    spiky = success.copy()
    spiky[10:13] = 1.0
    assert convergence_steps(steps, spiky, window=5, fraction=0.95) == at
    collapsed = np.concatenate([np.full(90, 0.9), np.full(10, 0.3)])
    assert convergence_steps(steps, collapsed, window=5) is None, "not settled: it fell away at the end"


def test_convergence_skips_each_runs_warmup(tmp_path):
    """A resume resets every env: its first rows read 0 % until episodes finish, which is no dip."""
    success = np.concatenate([np.linspace(0, 0.9, 100), np.full(100, 0.9)])
    success[150:154] = 0.0  # the resumed run's first iterations
    wall = np.concatenate([np.arange(1, 151), np.arange(1, 51)]) * 3.0
    steps = np.arange(1, 201) * 1000.0
    path = tmp_path / "progress.csv"
    path.write_text("iteration,env_steps,wall_s,success_rate\n" + "".join(
        f"{i},{n:.0f},{w:.2f},{r:.5f}\n" for i, (n, w, r) in enumerate(zip(steps, wall, success))))
    read = read_progress(path, warmup=6)
    assert np.isnan(read[1][[0, 5, 150, 155]]).all() and not np.isnan(read[1][[6, 149, 156]]).any()
    at = convergence_steps(*read, window=5)
    assert at is not None and at < 150_000, "converged before the resume, not just after it"
    assert convergence_steps(*read_progress(path), window=5) > 150_000  # without the warm-up: the artifact


def test_throughput_benchmark_runs_on_cpu(tmp_path):
    """Two sizes, each measured in a process of its own with the options given (the memory a
    process has held for one size must not count towards the next)."""
    out = tmp_path / "throughput.json"
    res = subprocess.run([sys.executable, "-m", "dexloco.throughput", "--num-envs", "4", "6", "--sim-steps", "2",
                          "--env-steps", "2", "--train-iterations", "1", "--device", "cpu", "--out", str(out),
                          "train.num_steps_per_env=4", "train.ppo_update=cuda_graph"], capture_output=True, text=True,
                         timeout=600, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-2000:]
    rows = json.loads(out.read_text())
    assert [r["num_envs"] for r in rows] == [4, 6] and all(r["backend"] == "mujoco" for r in rows)
    assert rows[1]["train_overrides"] == rows[0]["train_overrides"]
    assert res.stderr.count("[1/1] ") == 2, "each size in a child process of its own"
    printed = [ln for ln in res.stdout.splitlines() if ln.startswith("| ") and ("| 4 |" in ln or "| 6 |" in ln)]
    assert len(printed) == 2, "one table, the parent's, with both rows"
    bad = subprocess.run([sys.executable, "-m", "dexloco.throughput", "--num-envs", "4", "6", "--device", "cpu",
                          "--out", str(tmp_path / "bad.json"), "sim.nconmx=3"], capture_output=True, text=True,
                         timeout=600, cwd=ROOT)
    assert bad.returncode == 2 and "error: unknown config key 'sim.nconmx'" in bad.stderr, bad.stderr[-2000:]
    assert "Traceback" not in bad.stderr and not (tmp_path / "bad.json").exists(), "refused before any size ran"
    twice = subprocess.run([sys.executable, "-m", "dexloco.throughput", "--num-envs", "4", "--device", "cpu",
                            "train.num_steps_per_env=4", "train.num_steps_per_env=8"], capture_output=True, text=True,
                           timeout=600, cwd=ROOT)
    assert twice.returncode == 2 and "error: argument 'train.num_steps_per_env' given twice" in twice.stderr
    for key in ("device", "sim_steps_per_s", "env_steps_per_s", "train_steps_per_s", "gpu_mem_gb", "versions"):
        assert key in rows[0]
    assert rows[0]["train_overrides"] == {"num_steps_per_env": "4", "ppo_update": "cuda_graph"}
    split = rows[0]["train_loop_split"]
    assert set(split) == {"env_step", "ppo_update", "other"}
    assert split["env_step"] > 0 and split["ppo_update"] > 0 and split["other"] >= -1e-3
    assert abs(sum(split.values()) - 1.0) < 1e-3
    # the graphed update asked for on a CPU runs op by op (a CUDA graph needs CUDA); the table says so
    assert rows[0]["ppo_update"] == "cuda_graph" and rows[0]["ppo_update_cuda_graph"] is False
    assert rows[0]["policy_step_cuda_graph"] is False and rows[0]["torch_compile_mode"] is None
    table = out.with_suffix(".md").read_text()
    assert "| device |" in table and "cuda_graph (ran op by op) |" in table


def test_throughput_table_names_a_compiled_update():
    """rsl-rl's torch.compile of the networks is a train override; the row's label says so."""
    from dexloco.throughput import _update_label

    assert _update_label({"ppo_update": "rsl_rl", "torch_compile_mode": "default"}) == "rsl_rl, torch.compile default"
    assert _update_label({"ppo_update": "cuda_graph", "ppo_update_cuda_graph": True}) == "cuda_graph"
    assert _update_label({}) == "rsl_rl", "rows from before train.ppo_update ran rsl-rl's update"


def test_graph_parity_check_runs_on_cpu(tmp_path):
    """On CPU no graph is captured and Warp's CPU physics is deterministic: all three runs agree."""
    out = tmp_path / "parity.json"
    res = subprocess.run([sys.executable, "-m", "dexloco.throughput", "--graph-parity", "8", "--env-steps", "6",
                          "--device", "cpu", "--out", str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["graph_active"] is False and report["envs_compared"] > 0
    for pair in ("graph_vs_eager", "eager_vs_eager"):
        assert report[pair]["trunk_pos_max_m"] == 0.0 and report[pair]["mean_reward_max"] == 0.0


@pytest.mark.parametrize("task", ["confined_e2e", "confined_hier", "confined_param"])
def test_shipped_policies_replay_on_cpu(tmp_path, task):
    """pretrained/<task> replays with play.py on a CPU machine; the trunk stays up, and every
    shipped policy (each succeeds on most easy terrains) heads down the tunnel. Given a task and no
    checkpoint, play.py takes the shipped one and writes under logs/play/, not into pretrained/."""
    checkpoint = shipped_checkpoint(task)
    assert checkpoint is not None, f"pretrained/{task} holds no checkpoint"
    res = run("play.py", f"task={task}", "steps=150", "level=easy", "video=false", "device=cpu", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert f"the shipped {task} policy, {checkpoint}" in res.stderr
    out = tmp_path / "logs" / "play" / task / f"{checkpoint.stem}_easy_s0"
    trunk = np.load(out / "trajectory.npz")["trunk_pos"]
    assert len(trunk) == 150 and trunk[:, 2].min() > 0.1, "it stays on its feet for 3 s"
    assert trunk[-1, 0] - trunk[0, 0] > 0.5, "a policy that succeeds covers half a metre in 3 s"


def test_pool_usage_reports_peaks_within_the_pools():
    from dexloco.pool_usage import measure

    checkpoint = shipped_checkpoint("confined_hier")
    assert checkpoint is not None
    row = measure("tumble", str(checkpoint), num_envs=4, steps=5, device="cpu")
    assert 1 <= row["peak_contacts_one_world"] <= 4 * row["peak_contacts_per_world_pooled"]  # a Go1 lands on its feet
    assert row["peak_broadphase_pairs_per_world_pooled"] >= row["peak_contacts_per_world_pooled"]
    assert row["peak_constraint_rows_one_world"] >= 3 * row["peak_contacts_one_world"]  # condim 3: ≥ 3 rows each
    assert row["nconmax_margin"] > 1 and row["njmax_margin"] > 1
