"""The watched child process behind the expert-rollout tests: a sleeping child is killed as hung, a busy one
is left to finish, a failing one is an error."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.isolated import _run_watched

PY = [sys.executable, "-c"]


def test_idle_child_is_killed_as_hung():
    stacks = []
    assert _run_watched(PY + ["import time; time.sleep(600)"], idle_s=4.0, wall_s=300.0, stacks=stacks) == "hung"
    assert len(stacks) == 1           # one dump attempted; a file only where gdb is installed and may attach
    if stacks[0] is not None:
        assert "Thread" in stacks[0].read_text()


def test_busy_child_runs_past_the_idle_limit():
    busy = "import time\nt = time.time()\nwhile time.time() - t < 7: pass"
    assert _run_watched(PY + [busy], idle_s=4.0, wall_s=300.0) == "ok"


def test_wall_limit_and_failure():
    spin = "while True: pass"
    assert _run_watched(PY + [spin], idle_s=300.0, wall_s=3.0) == "slow"
    with pytest.raises(RuntimeError, match="status 3"):
        _run_watched(PY + ["raise SystemExit(3)"], idle_s=60.0, wall_s=60.0)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs Linux CPU affinity")
def test_rollout_child_pins_itself_to_one_cpu():
    """The rollout child runs on one CPU, so XLA:CPU's pool has one worker (the Cholesky deadlock needs two)."""
    code = ("import os; from tests.isolated import _pin_to_one_cpu; before = os.sched_getaffinity(0); "
            "_pin_to_one_cpu(); after = os.sched_getaffinity(0); "
            "assert len(after) == 1 and after <= before, (before, after)")
    subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1], check=True)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux CPU affinity and two allowed CPUs")
def test_children_of_two_xdist_workers_take_different_cpus():
    """Under `pytest -n 2` the two workers' rollout children each pin to a CPU of their own, not both to the first."""
    code = "import os; from tests.isolated import _pin_to_one_cpu; _pin_to_one_cpu(); print(*os.sched_getaffinity(0))"
    root = Path(__file__).resolve().parents[1]
    got = [subprocess.run([sys.executable, "-c", code], cwd=root, check=True, capture_output=True, text=True,
                          env={**os.environ, "PYTEST_XDIST_WORKER": w}).stdout.split() for w in ("gw0", "gw1")]
    assert all(len(g) == 1 for g in got) and got[0] != got[1], got
