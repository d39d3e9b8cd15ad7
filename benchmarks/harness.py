"""Compile in parallel, time in series: many GPU benchmark cases inside one short device call.

XLA compilation (and autotuning) of each case takes a minute or more on the CPU side, while its timed part
takes seconds. The driver starts a wave of worker processes that build and compile at the same time; only
when every worker of the wave is ready does it let them run, one at a time, so no timed region overlaps
another process's compilation, autotuning or execution.

A worker is `python SCRIPT --worker JSON_SPEC`; the script calls `serve(setup)`, where `setup(spec)` builds
and compiles and returns `timed()`, a function that does its own warm-up, runs the timed region and returns
the result dict. Each worker gets `mem` (a fraction of the card, XLA_PYTHON_CLIENT_MEM_FRACTION) so a wave's
workers fit on the card together.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Case:
    name: str
    script: str                      # path of the benchmark script, relative to the repo root
    spec: dict                       # passed to the script's setup
    mem: float = 0.1                 # fraction of device memory this worker may take
    env: dict = field(default_factory=dict)


def serve(setup) -> None:
    """Worker side: setup(spec) -> timed; print READY, wait for GO on stdin, then print RESULT json."""
    spec = json.loads(sys.argv[sys.argv.index("--worker") + 1])
    t0 = time.perf_counter()
    timed = setup(spec)
    print(f"READY {time.perf_counter() - t0:.1f}", flush=True)
    if sys.stdin.readline().strip() != "GO":
        return
    result = timed()
    print("RESULT " + json.dumps(result), flush=True)


class _Worker:
    def __init__(self, case: Case, log_dir: Path):
        env = dict(os.environ, PYTHONUNBUFFERED="1", XLA_PYTHON_CLIENT_PREALLOCATE="false",
                   XLA_PYTHON_CLIENT_MEM_FRACTION=f"{case.mem:.3f}", **case.env)
        self.case = case
        self.log = open(log_dir / f"{case.name}.log", "w")
        self.proc = subprocess.Popen([sys.executable, case.script, "--worker", json.dumps(case.spec)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, text=True,
                                     env=env)
        self.ready = threading.Event()
        self.compile_s = None
        self.result = None
        self.lines = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line)
            if line.startswith("READY"):
                self.compile_s = float(line.split()[1])
                self.ready.set()
            elif line.startswith("RESULT "):
                self.result = json.loads(line[len("RESULT "):])
        self.ready.set()  # exited (possibly without READY)

    def go(self, timeout: float) -> dict:
        if self.proc.poll() is not None or self.compile_s is None:
            return self.error("exited during setup")
        self.proc.stdin.write("GO\n")
        self.proc.stdin.flush()
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.error(f"timed region ran past {timeout:.0f} s")
        self.reader.join(timeout=5)
        if self.result is None:
            return self.error(f"exited with {self.proc.returncode} and no result")
        return dict(self.result, case=self.case.name, compile_s=self.compile_s)

    def error(self, what: str) -> dict:
        self.kill()
        self.log.flush()
        # XLA's autotuner warns on every contended timing ("Delay kernel timed out"): not the cause, drop it
        lines = [ln for ln in Path(self.log.name).read_text().splitlines() if "Delay kernel timed out" not in ln]
        tail = "\n".join(lines)[-1200:]
        return {"case": self.case.name, "error": f"{what}: {tail}"}

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def waves(cases: list[Case], max_parallel: int, mem_budget: float) -> list[list[Case]]:
    """Greedy packing in the given order: a wave holds at most max_parallel cases and mem_budget of memory."""
    out, cur, used = [], [], 0.0
    for c in cases:
        if cur and (len(cur) >= max_parallel or used + c.mem > mem_budget):
            out.append(cur)
            cur, used = [], 0.0
        cur.append(c)
        used += c.mem
    return out + ([cur] if cur else [])


def run(cases: list[Case], *, log_dir: Path, max_parallel: int = 6, mem_budget: float = 0.9,
        setup_timeout: float = 300, run_timeout: float = 120, deadline: float | None = None,
        end: float | None = None, reserve_s: float = 20.0,
        on_result=None, hold: Path | None = None, hold_max_s: float = 600) -> list[dict]:
    """Run every case; returns their result dicts in order (errors as {"case", "error"}).

    deadline: a time.monotonic() value after which no new wave starts (its cases are reported as skipped).
    end: a time.monotonic() value by which the timing should be over (the device call's own limit): a wave's
    setup then waits at most until `end` minus `reserve_s` per case of the wave (and never past setup_timeout,
    which may be infinite only when `end` is given).
    on_result(result): called after each case, e.g. to rewrite the tables so a killed call keeps them.
    hold: while this file exists (at most hold_max_s), timing waits: other GPU work of the call is running.
    """
    if end is None and setup_timeout == float("inf"):
        raise ValueError("harness.run: an infinite setup_timeout needs an end")
    log_dir.mkdir(parents=True, exist_ok=True)
    results = []
    for wave in waves(cases, max_parallel, mem_budget):
        if deadline is not None and time.monotonic() > deadline:
            for c in wave:
                results.append({"case": c.name, "error": "skipped: the call's time budget was spent"})
                if on_result:
                    on_result(results[-1])
            continue
        print(f"wave: {[c.name for c in wave]}", flush=True)
        workers = [_Worker(c, log_dir) for c in wave]
        t0 = time.monotonic()
        limit = setup_timeout
        if end is not None:
            limit = min(limit, end - t0 - reserve_s * len(wave))
        for w in workers:
            w.ready.wait(timeout=max(1.0, limit - (time.monotonic() - t0)))
        print(f"  compiled in {time.monotonic() - t0:.0f} s", flush=True)
        t_hold = time.monotonic()
        while hold is not None and hold.exists() and time.monotonic() - t_hold < hold_max_s:
            time.sleep(1.0)
        if hold is not None and time.monotonic() - t_hold > 1:
            print(f"  waited {time.monotonic() - t_hold:.0f} s for {hold} to go", flush=True)
        # Stop every worker that is not ready before timing anything: a worker still compiling or autotuning
        # would share the CPU and the GPU with the timed regions.
        late = {}
        for w in workers:
            if w.compile_s is None:
                if w.ready.is_set():  # its output closed: it is exiting (a traceback), not still compiling
                    try:
                        w.proc.wait(timeout=5)
                    except subprocess.TimeoutExpired:
                        pass
                late[id(w)] = w.error(f"not ready after {max(limit, 1.0):.0f} s" if w.proc.poll() is None
                                      else "exited during setup")
        for w in workers:
            r = late.get(id(w)) or w.go(run_timeout)
            results.append(r)
            print(f"  {json.dumps(r)[:400]}", flush=True)
            if on_result:
                on_result(r)
        for w in workers:
            w.kill()
            w.log.close()
    return results
