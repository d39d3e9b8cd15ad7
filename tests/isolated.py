"""Scripted-expert rollouts for the tests, run in a child process that is watched for the XLA:CPU hang.

jaxlib 0.10.2's XLA:CPU now and then deadlocks in long batched MJX rollouts: every thread asleep, the caller
waiting forever (seen in the 200-seed transfer-cube rollout and in sushi cut at 50 worlds, about one full test
run in four). `--xla_cpu_multi_thread_eigen=false` made it rarer but not impossible. So the tests run these
rollouts in a child process; a child whose CPU time stops advancing is a hung one, and is killed and run again.
The rollout is deterministic, so a second attempt gives the same numbers; the persistent compilation cache
means it does not compile again.

The cause, from a hung CI child's native stacks (gdb, sixth session): both threads of XLA:CPU's two-thread
pool sat in jaxlib's batched LAPACK Cholesky (`lapack_spotrf_ffi`, the MJX Newton solver's factorisation,
batched over worlds), each inside `jax::ParallelBatchMap` waiting on a `BlockingCounter` for batch tasks it
had queued on that same, now full, pool. So the child pins itself to one CPU before JAX starts, which gives
the pool one worker (not yet proven hang-free: one pinned 200-seed insertion rollout finished, in 121 s
against 105-151 s unpinned on these 2 cores). The watchdog stays.

    python -m tests.isolated TASK N_SEEDS SEED OUT.npz     (the child; writes traj arrays + "success")
"""

import os
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
IDLE_S = 90.0        # a child that used < 1 s of CPU in this long is hung (compiling or stepping keeps it busy)
WALL_S = 1800.0      # and none may take longer than this in all


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process and its threads (Linux /proc), or None where unreadable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _dump_stacks(pid: int) -> Path | None:
    """Every thread's native stack of a hung process (gdb, where installed), written to a file for a bug report;
    None where gdb is missing or cannot attach."""
    if shutil.which("gdb") is None:
        return None
    out = Path(tempfile.gettempdir()) / f"ditjax_hang_{pid}.txt"
    try:
        res = subprocess.run(["gdb", "-p", str(pid), "-batch", "-ex", "thread apply all bt"], capture_output=True,
                             text=True, timeout=120)
    except (OSError, subprocess.SubprocessError):
        return None
    out.write_text(res.stdout + res.stderr)
    return out if "Thread" in res.stdout else None


def _run_watched(cmd: list[str], idle_s: float, wall_s: float, stacks: list | None = None) -> str:
    """Runs `cmd`; returns "ok", "hung" (CPU idle for idle_s) or "slow" (past wall_s). Raises if it failed.
    A hung child's native stacks are dumped first (see _dump_stacks); their file is appended to `stacks`."""
    proc = subprocess.Popen(cmd, cwd=ROOT, env=os.environ.copy())
    start = last_busy = time.monotonic()
    last_cpu = 0.0
    while proc.poll() is None:
        time.sleep(2.0)
        now, cpu = time.monotonic(), _cpu_seconds(proc.pid)
        if cpu is not None and cpu - last_cpu >= 1.0:
            last_cpu, last_busy = cpu, now
        verdict = "hung" if now - last_busy > idle_s else "slow" if now - start > wall_s else None
        if verdict:
            if verdict == "hung" and stacks is not None:
                stacks.append(_dump_stacks(proc.pid))
            proc.kill()
            proc.wait()
            return verdict
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[2:])} exited with status {proc.returncode}")
    return "ok"


def expert_rollout(task: str, n_seeds: int, seed: int = 2024, *, attempts: int = 3, idle_s: float = IDLE_S,
                   wall_s: float = WALL_S) -> tuple[dict, np.ndarray]:
    """(traj, success) of `envs.experts.run_episodes` on `split(PRNGKey(seed), n_seeds)` with the task's
    default expert, as numpy arrays, computed in a watched child process."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "traj.npz"
        cmd = [sys.executable, "-m", "tests.isolated", task, str(n_seeds), str(seed), str(out)]
        for attempt in range(1, attempts + 1):
            stacks = []
            verdict = _run_watched(cmd, idle_s, wall_s, stacks)
            if verdict == "ok":
                break
            where = f"; native stacks in {stacks[0]}" if stacks and stacks[0] else ""
            warnings.warn(f"{task} expert rollout, attempt {attempt}: child {verdict}, killed{where}")
        else:
            raise RuntimeError(f"{task} expert rollout did not finish in {attempts} attempts")
        with np.load(out, allow_pickle=False) as z:
            traj = {k: z[k] for k in z.files}
    return traj, traj.pop("success")


def _pin_to_one_cpu() -> None:
    """Before JAX starts: one schedulable CPU, so XLA:CPU sizes its thread pool to one (see the module text).
    Under pytest-xdist each worker's children take a CPU of their own (worker gwK: the K-th allowed CPU, modulo
    their number), so two workers' rollouts do not share one core."""
    if hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
        k = int(worker[2:]) if worker[2:].isdigit() else 0
        os.sched_setaffinity(0, {cpus[k % len(cpus)]})


def _child(task: str, n_seeds: int, seed: int, out: str) -> None:
    _pin_to_one_cpu()
    import tests.conftest  # noqa: F401  (the same XLA flags and compilation cache as the test process)
    import jax
    import envs
    from envs import experts
    env = envs.make(task, cameras=())
    traj, success = experts.run_episodes(env, jax.random.split(jax.random.PRNGKey(seed), n_seeds))
    arrays = {k: np.asarray(v) for k, v in jax.device_get(traj).items() if k != "images"}
    tmp = out + ".part"
    with open(tmp, "wb") as f:
        np.savez(f, success=np.asarray(success), **arrays)
    os.replace(tmp, out)


if __name__ == "__main__":
    _child(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
