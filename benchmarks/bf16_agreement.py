"""Issue 8's numerical check: does bf16 training follow the f32 loss curve (within 5%) on a fixed dataset?

    python benchmarks/bf16_agreement.py [--data DIR] [--preset tiny] [--steps 2000] [--batch 16] [--out DIR]
                                        [--floor-seed N]

Trains the same preset twice with `train.py` (same seed, so the same batches, timesteps, noise and dropout
masks), once in float32 and once with bf16 compute (f32 master weights), and compares the per-step losses
averaged over windows of 10% of the run. Without --data it uses train.py's built-in default demonstrations.
With --floor-seed N a third run, f32 at seed N (other batches, noise and initial weights), gives the
run-to-run spread of the same window means: the noise floor against which the bf16 gap can be read. The
verdict stays the bf16 gap against the 5% tolerance.
A run whose folder already holds a finished metrics log (from an earlier, interrupted invocation with the
same --out) is reused rather than trained again.
Writes DIR/agreement.md (the window table and the verdict) and DIR/loss_f32_vs_bf16.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
TOLERANCE = 0.05


def losses(run: Path) -> np.ndarray:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return np.array([(r["step"], r["loss"]) for r in rows if "loss" in r and "step" in r], np.float64)


def compare(f32: np.ndarray, bf16: np.ndarray, windows: int = 10) -> list[dict]:
    """Window means of both curves over the steps they share, and the relative gap of each window."""
    steps = np.intersect1d(f32[:, 0], bf16[:, 0])
    a = dict(zip(f32[:, 0], f32[:, 1]))
    b = dict(zip(bf16[:, 0], bf16[:, 1]))
    out = []
    for chunk in np.array_split(steps, windows):
        if len(chunk) == 0:
            continue
        ma, mb = np.mean([a[s] for s in chunk]), np.mean([b[s] for s in chunk])
        out.append({"steps": f"{int(chunk[0])}-{int(chunk[-1])}", "f32": ma, "bf16": mb, "gap": (mb - ma) / ma})
    return out


def _rows(table: list[dict]) -> list[str]:
    """Markdown rows of a `compare` table (its "f32" column is the baseline run, "bf16" the other)."""
    return [f"| {r['steps']} | {r['f32']:.4f} | {r['bf16']:.4f} | {100 * r['gap']:+.2f}% |" for r in table]


def report(runs: dict, preset: str, steps: int, batch: int, floor_seed: int | None = None) -> tuple[str, str]:
    """The markdown report and the verdict ("pass"/"fail") from the runs' (step, loss) arrays."""
    table = compare(runs["f32"], runs["bf16"])
    judged = table[1:]  # the first window is the fast initial drop, where a step's offset dominates
    worst = max(abs(r["gap"]) for r in judged)
    verdict = "pass" if worst <= TOLERANCE else "fail"
    lines = [f"`{preset}`, {steps} steps, batch {batch}, seed 0; windows of {steps // 10} steps; "
             f"worst gap after the first window {100 * worst:.2f}% (tolerance {100 * TOLERANCE:.0f}%): **{verdict}**",
             "", "| steps | f32 loss | bf16 loss | gap |", "| --- | --- | --- | --- |"]
    lines += _rows(table)
    if floor_seed is not None:
        floor = compare(runs["f32"], runs[f"f32_seed{floor_seed}"])
        worst_floor = max(abs(r["gap"]) for r in floor[1:])
        inside = "inside" if worst <= worst_floor else "outside"
        lines += ["", f"Noise floor, f32 at seed {floor_seed} against seed 0: worst gap after the first window "
                  f"{100 * worst_floor:.2f}%. The bf16 gap ({100 * worst:.2f}%) is {inside} f32's own run-to-run "
                  "spread (the verdict above stays the tolerance's)", "",
                  f"| steps | f32 seed 0 | f32 seed {floor_seed} | gap |", "| --- | --- | --- | --- |"]
        lines += _rows(floor)
    return "\n".join(lines) + "\n", verdict


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--out", type=Path, default=Path("runs/bf16_agreement"))
    p.add_argument("--floor-seed", type=int, default=None, help="also train f32 at this seed (the noise floor)")
    a = p.parse_args(argv)
    import train
    from ditjax.metrics_log import plot_curves
    runs = {}
    plan = [("f32", 0, []), ("bf16", 0, ["--bf16"])]
    if a.floor_seed is not None:
        plan.append((f"f32_seed{a.floor_seed}", a.floor_seed, []))
    for name, seed, extra in plan:
        run = a.out / name
        done = losses(run) if (run / "metrics.jsonl").is_file() else np.zeros((0, 2))
        if len(done) and done[:, 0].max() >= a.steps:  # finished in an earlier call: a killed call loses one run
            print(f"{name}: reusing the finished run in {run}")
            runs[name] = done
            continue
        args = ["--preset", a.preset, "--steps", str(a.steps), "--batch-size", str(a.batch), "--out", str(run),
                "--log-every", "1", "--save-every", str(a.steps), "--no-progress", "--seed", str(seed),
                "--overwrite"] + extra  # an unfinished run (a killed call) starts over
        if a.data:
            args += ["--data", str(a.data)]
        if train.main(args) != 0:
            raise SystemExit(f"the {name} run failed")
        runs[name] = losses(run)
    text, verdict = report(runs, a.preset, a.steps, a.batch, a.floor_seed)
    print(text)
    (a.out / "agreement.md").write_text(text)
    smooth = {}
    for name, xy in runs.items():
        k = max(1, len(xy) // 100)
        n = len(xy) // k * k
        smooth[name] = np.stack([xy[:n, 0].reshape(-1, k).mean(1), xy[:n, 1].reshape(-1, k).mean(1)], 1)
    plot_curves(smooth, a.out / "loss_f32_vs_bf16.png", title=f"{a.preset}: f32 vs bf16 training loss", log_y=True)
    return 0 if verdict == "pass" else 1


if __name__ == "__main__":
    sys.exit(main())
