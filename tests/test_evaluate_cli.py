"""evaluate.py end to end on a saved tiny checkpoint: the report, a video, worlds per call and the mismatch error."""

import dataclasses
import json
import re
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import ditjax
from ditjax import train as T
from ditjax.data.normalize import NormStats, stats_to_dict

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import evaluate  # noqa: E402

TASK = "aloha_transfer_cube"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A checkpoint as train.py writes it: a tiny policy on one camera of the task, 32x32 images."""
    cfg = ditjax.PolicyConfig.preset("tiny", cameras=("cam_high",), image_size=(32, 32), proprio_dim=14,
                                     action_dim=14, chunk=8, sample_steps=2)
    policy = ditjax.make_policy(cfg)
    state = T.init_state(policy, T.TrainConfig(steps=1), jax.random.PRNGKey(0))
    d = 14
    stats = {k: NormStats(mean=np.zeros(d, np.float32), std=np.ones(d, np.float32),
                          min=-np.ones(d, np.float32) * 2, max=np.ones(d, np.float32) * 2)
             for k in ("proprio", "actions")}
    meta = {"policy_config": dataclasses.asdict(cfg), "stats": stats_to_dict(stats), "task": TASK,
            "instructions": ["transfer the cube"], "text_encoder": None}
    run = tmp_path_factory.mktemp("run")
    T.save_state(run, state, meta)
    return run


def test_report_video_and_padding_of_the_last_call(run_dir, tmp_path, monkeypatch, capsys):
    out = tmp_path / "eval"
    import envs
    make = envs.make

    def short_make(*args, **kwargs):  # a 4-step task, so that --steps 6 runs past its end
        env = make(*args, **kwargs)
        env.horizon = 4
        return env
    monkeypatch.setattr(envs, "make", short_make)
    # 3 episodes at 2 worlds per call: the second call is padded to 2 worlds and the extra result dropped;
    # 3 videos asked for, of which the first call holds 2; --steps 6 is cut to the task's 4.
    rc = evaluate.main(["--checkpoint", str(run_dir), "--episodes", "3", "--worlds", "2", "--steps", "6",
                        "--query-every", "2", "--videos", "3", "--devices", "1", "--cublas-gemms", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "videos: 2 (the first compiled call's episodes" in printed and "running 4" in printed
    report = json.loads((out / "report.json").read_text())
    assert report["task"] == TASK and report["episodes"] == 3 and report["steps"] == 4
    assert report["devices"] == 1 and report["query_every"] == 2
    # the bare flag is "on": the GPU compiler option went to the program (the CPU ignores it)
    assert report["cublas_gemms"] is True and report["cublas_gemms_mode"] == "on"
    per_seed = report["summary"]["per_seed"]
    assert len(per_seed) == 1 and per_seed[0]["episodes"] == 3 and 0.0 <= per_seed[0]["success"] <= 1.0
    assert report["length_mean"] == [4.0] and report["diverged"] == [0]
    assert report["compile_s"] > 0 and report["wall_s"] > 0 and report["env_steps_per_s"] > 0
    per_ep = report["per_episode"]
    assert {k: np.shape(v) for k, v in per_ep.items()} == {k: (1, 3) for k in per_ep}
    success, success_step = np.array(per_ep["success"]), np.array(per_ep["success_step"])
    assert np.array_equal(success > 0, success_step >= 0) and np.all(success_step <= 4)
    assert abs(np.mean(success) - per_seed[0]["success"]) < 1e-6
    assert (out / "success_by_step.png").stat().st_size > 1000
    assert report["complete"] and report["episodes_done"] == 3
    instr = np.array(per_ep["instruction"])  # each episode's instruction, drawn at reset: a valid index
    assert instr.shape == (1, 3) and np.all((instr >= 0) & (instr < len(report["instructions"])))
    assert sum(r["episodes"] for r in report["per_instruction"]) == 3
    stages = report["stages"]
    assert stages["names"] == ["right touches", "lifted", "left touches", "transferred"]
    reached = np.array(stages["reached"][0])  # share with stage >= k: nested; the last one is success
    assert reached.shape == (4,) and np.all(np.diff(reached) <= 0) and abs(reached[-1] - per_seed[0]["success"]) < 1e-6
    for e in (0, 1):
        video = out / f"run0_episode{e}.mp4"
        assert video.exists() and video.stat().st_size > 1000
    assert not (out / "run0_episode2.mp4").exists()


def test_a_crash_keeps_the_episodes_already_done(run_dir, tmp_path, monkeypatch):
    """The second of two compiled calls dies: report.json holds the first call's episodes, marked incomplete."""
    calls = []
    real_get = jax.device_get

    def failing_get(x):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("simulated device failure")
        return real_get(x)

    monkeypatch.setattr(jax, "device_get", failing_get)
    out = tmp_path / "crash"
    with pytest.raises(RuntimeError, match="simulated"):
        evaluate.main(["--checkpoint", str(run_dir), "--episodes", "3", "--worlds", "2", "--steps", "4",
                       "--query-every", "2", "--videos", "0", "--devices", "1", "--out", str(out)])
    report = json.loads((out / "report.json").read_text())
    assert not report["complete"] and report["episodes_done"] == 2 and report["episodes"] == 3
    assert report["cublas_gemms_mode"] == "auto" and report["cublas_gemms"] is False  # the CPU: XLA's default
    assert report["summary"]["per_seed"][0]["episodes"] == 2
    assert np.shape(report["per_episode"]["success"]) == (1, 2)
    # A rerun into the same folder dies while compiling: the earlier report, even a complete one, must not
    # survive as if it were this run's.
    (out / "report.json").write_text(json.dumps(dict(report, complete=True, episodes_done=3)))

    def failing_compile(self, *a, **k):
        raise RuntimeError("simulated compiler failure")

    monkeypatch.setattr(jax.stages.Lowered, "compile", failing_compile)
    with pytest.raises(RuntimeError, match="simulated"):
        evaluate.main(["--checkpoint", str(run_dir), "--episodes", "3", "--worlds", "2", "--steps", "4",
                       "--query-every", "2", "--videos", "0", "--devices", "1", "--out", str(out)])
    report = json.loads((out / "report.json").read_text())
    assert not report["complete"] and report["episodes_done"] == 0 and "per_episode" not in report


def test_worlds_are_cut_to_what_fits_the_device_memory(run_dir, tmp_path, monkeypatch, capsys):
    """With a device limit that the 2-world rollout just fits (XLA's memory analysis; the CPU reports no limit,
    so the test sets one), an evaluation without --worlds compiles again for fewer worlds until it fits and
    still runs every episode; with --worlds 4 it warns, naming a count that should fit, and runs as asked."""
    from ditjax import evaluation as ev
    seen = []  # (worlds, bytes) of every compiled rollout
    real_bytes = ev.compiled_bytes

    def spy(compiled):
        seen.append((compiled.args_info[0][2].shape[0], real_bytes(compiled)))
        return seen[-1][1]

    monkeypatch.setattr(ev, "compiled_bytes", spy)
    argv = ["--checkpoint", str(run_dir), "--episodes", "4", "--steps", "4", "--query-every", "2", "--videos", "0",
            "--devices", "1"]
    for w in ("2", "4"):  # no limit: as asked
        assert evaluate.main(argv + ["--worlds", w, "--out", str(tmp_path / w)]) == 0
    (w2, need2), (w4, need4) = seen
    assert (w2, w4) == (2, 4) and need4 > need2  # the analysis grows with the worlds
    # without --worlds: all episodes, up to DEFAULT_WORLDS_PER_DEVICE (the same program and episodes as --worlds 2)
    cap = ev.DEFAULT_WORLDS_PER_DEVICE
    monkeypatch.setattr(ev, "DEFAULT_WORLDS_PER_DEVICE", 2)
    assert evaluate.main(argv + ["--out", str(tmp_path / "capped")]) == 0
    capped = json.loads((tmp_path / "capped" / "report.json").read_text())
    assert capped["worlds_per_call"] == 2 and capped["complete"] and capped["episodes_done"] == 4
    assert capped["per_episode"] == json.loads((tmp_path / "2" / "report.json").read_text())["per_episode"]
    monkeypatch.setattr(ev, "DEFAULT_WORLDS_PER_DEVICE", cap)
    # 2 worlds fit with half a world's bytes to spare (the growth is close to, not exactly, linear); 3 do not
    limit = int((need2 + 0.25 * (need4 - need2)) / ev.MEMORY_MARGIN)
    monkeypatch.setattr(ev, "device_memory_limit", lambda device: limit)
    seen.clear()
    assert evaluate.main(argv + ["--out", str(tmp_path / "auto")]) == 0
    worlds = [w for w, _ in seen]
    assert worlds[0] == 4 and worlds[-1] == 2 and all(a > b for a, b in zip(worlds, worlds[1:]))
    assert seen[0][1] == need4 and seen[-1][1] == need2
    assert "compiling for" in capsys.readouterr().out
    report = json.loads((tmp_path / "auto" / "report.json").read_text())
    assert report["complete"] and report["episodes_done"] == 4 and report["worlds_per_call"] == 2
    two = json.loads((tmp_path / "2" / "report.json").read_text())
    assert report["per_episode"] == two["per_episode"]  # the same program and episodes as --worlds 2
    # --worlds given: a warning naming a count that should fit, then the run as asked
    assert evaluate.main(argv + ["--worlds", "4", "--out", str(tmp_path / "explicit")]) == 0
    assert re.search(r"warning: --worlds 4: the rollout of 4 worlds per device needs .* --worlds [23] should fit",
                     capsys.readouterr().err)
    assert json.loads((tmp_path / "explicit" / "report.json").read_text())["worlds_per_call"] == 4
    # the estimate: in proportion beyond the parameters from one program, along a line from two
    assert ev.worlds_that_fit([(8, 10_000)], fixed=2_000, limit=5_000, margin=1.0) == 3
    assert ev.worlds_that_fit([(8, 10_000)], fixed=6_000, limit=5_000, margin=1.0) == 0
    assert ev.worlds_that_fit([(8, 10_000), (4, 9_000)], fixed=2_000, limit=8_500, margin=1.0) == 2


TWO_DEVICE_SCRIPT = """
import os, sys
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
sys.path.insert(0, sys.argv[1])
import evaluate
sys.exit(evaluate.main(["--checkpoint", sys.argv[2], "--episodes", "1", "--steps", "2", "--query-every", "2",
                        "--videos", "2", "--devices", "2", "--out", sys.argv[3]]))
"""


def test_fewer_episodes_than_devices_keeps_videos_to_the_episodes(run_dir, tmp_path):
    """One episode on two devices runs two worlds (one is padding): one video, of the real episode."""
    import os
    import subprocess
    script = tmp_path / "two.py"
    script.write_text(TWO_DEVICE_SCRIPT)
    out = tmp_path / "eval2"
    proc = subprocess.run([sys.executable, str(script), str(ROOT), str(run_dir), str(out)], capture_output=True,
                          text=True, cwd=ROOT, env=dict(os.environ, JAX_PLATFORMS="cpu"), timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert report["devices"] == 2 and report["complete"] and np.shape(report["per_episode"]["success"]) == (1, 1)
    assert sorted(p.name for p in out.glob("*.mp4")) == ["run0_episode0.mp4"]


@pytest.mark.parametrize("flag", ["--episodes 0", "--worlds 0", "--steps 0", "--query-every 0", "--videos -1",
                                  "--ddim-steps 0"])
def test_counts_that_cannot_work_are_refused_before_anything_loads(flag, capsys):
    with pytest.raises(SystemExit) as exit_info:
        evaluate.parse_args(["--checkpoint", "runs/none", *flag.split()])
    assert exit_info.value.code == 2 and f"{flag}: must be at least" in capsys.readouterr().err


def test_bad_device_count_and_mismatched_task_are_refused(run_dir, tmp_path):
    with pytest.raises(SystemExit, match="--devices 99"):
        evaluate.main(["--checkpoint", str(run_dir), "--episodes", "1", "--devices", "99", "--out", str(tmp_path)])
    from ditjax.errors import ConfigError
    from ditjax.evaluation import MismatchError
    with pytest.raises(ConfigError, match="unknown task 'aloha_nope'"):
        evaluate.main(["--checkpoint", str(run_dir), "--task", "aloha_nope", "--episodes", "1", "--out", str(tmp_path)])
    # a 14-D bimanual checkpoint on the single-arm Franka task: every mismatch is named in one error
    with pytest.raises(MismatchError, match=r"cam_high.*action dimension 14 != the task's 7"):
        evaluate.main(["--checkpoint", str(run_dir), "--task", "franka_toast", "--episodes", "1",
                       "--out", str(tmp_path)])


def test_several_tasks_in_one_call(run_dir, tmp_path):
    """`--task A B`: a report folder per task, each run's average over the tasks; every task is checked
    before anything runs, and a task named twice is refused."""
    out = tmp_path / "multi"
    rc = evaluate.main(["--checkpoint", str(run_dir), "--task", TASK, "aloha_insertion", "--episodes", "2",
                        "--steps", "2", "--query-every", "2", "--videos", "0", "--devices", "1", "--out", str(out)])
    assert rc == 0
    both = json.loads((out / "tasks.json").read_text())
    assert both["tasks"] == [TASK, "aloha_insertion"]
    per_task = [json.loads((out / t / "report.json").read_text()) for t in both["tasks"]]
    assert [r["task"] for r in per_task] == both["tasks"]
    expected = np.mean([r["summary"]["per_seed"][0]["success"] for r in per_task])
    assert abs(both["average"]["per_seed"][0]["success"] - expected) < 1e-9
    from ditjax.evaluation import MismatchError
    late = tmp_path / "late"
    with pytest.raises(MismatchError, match="action dimension 14 != the task's 7"):
        evaluate.main(["--checkpoint", str(run_dir), "--task", TASK, "franka_toast", "--episodes", "1",
                       "--out", str(late)])
    assert not late.exists()  # the Franka mismatch was found before the first task ran
    with pytest.raises(SystemExit, match="named twice"):
        evaluate.main(["--checkpoint", str(run_dir), "--task", TASK, TASK, "--out", str(late)])


def test_periodic_eval_and_its_best_checkpoint(run_dir, tmp_path):
    """train.py's periodic evaluation: the same rollout, repeatable for a step; the best weights it keeps
    (`RUN/best`) are a checkpoint evaluate.py reads."""
    from ditjax.evaluation import load_run, make_periodic_eval
    loaded = load_run(run_dir)
    policy = ditjax.make_policy(loaded.cfg)
    periodic = make_periodic_eval(policy, loaded.meta, task=TASK, episodes=2, steps=4, query_every=2)
    first = periodic(loaded.params, 10)
    stages = {f"reached/{n}" for n in ("right touches", "lifted", "left touches", "transferred")}
    assert set(first) == {"success", "progress"} | stages and 0.0 <= first["success"] <= 1.0
    assert first["reached/transferred"] == first["success"]  # the last stage is the success
    assert 0.0 <= first["progress"] <= 1.0 and periodic(loaded.params, 10) == first
    assert periodic(loaded.params, 20) == first  # the same episodes at every step: same params, same result
    T.save_best(tmp_path / "run", 10, loaded.params, dict(loaded.meta, eval=first))
    best = load_run(tmp_path / "run" / T.BEST)  # what evaluate.py --checkpoint RUN/best loads
    assert best.cfg == loaded.cfg and best.meta["eval"] == first and best.meta["step"] == 10
    for a, b in zip(jax.tree_util.tree_leaves(best.params), jax.tree_util.tree_leaves(loaded.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # XLA options reach the periodic rollout's program (train.py --eval-cublas-gemms): an unknown one is refused
    odd = make_periodic_eval(policy, loaded.meta, task=TASK, episodes=2, steps=4, query_every=2,
                             compiler_options={"xla_no_such_option": True})
    with pytest.raises(Exception, match="xla_no_such_option"):
        odd(loaded.params, 10)
