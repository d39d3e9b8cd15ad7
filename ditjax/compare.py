"""Paired comparison of two evaluations of the same episodes (two `report.json` files of `evaluate.py`).

    python -m ditjax.compare runs/a/eval_aloha_insertion/report.json runs/b/eval_aloha_insertion/report.json

`evaluate.py --seed S` plays the same episodes (same resets) for every run and every call, so two reports with
the same task, seed and episode count can be compared episode by episode. A paired test is much tighter than
comparing two Wilson intervals: the episodes both policies solve or both fail say nothing about the difference.
For 0/1 success it prints McNemar's exact test (a binomial test on the episodes where the two disagree) and the
difference in success with a 95% interval (Agresti-Min); for partial credit (sushi cut) a 95% interval from
the per-episode differences (normal approximation) only.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np

from ditjax.errors import InputError


class ComparisonError(InputError, ValueError):
    """Two reports that do not describe the same episodes."""


def mcnemar_exact(n01: int, n10: int) -> float:
    """Two-sided exact McNemar p-value: under no difference, each discordant episode goes either way with
    probability 1/2, so min(n01, n10) is a Binomial(n01 + n10, 1/2) tail (exact integers: no overflow at
    thousands of discordant episodes)."""
    n = n01 + n10
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(n01, n10) + 1))
    return min(1.0, float(Fraction(2 * tail, 2 ** n)))


def paired(a_B: np.ndarray, b_B: np.ndarray, z: float = 1.959964) -> dict:
    """Success of a and b on the same episodes, b - a with a 95% interval, and McNemar's p for 0/1 success.

    0/1 success: the Agresti-Min interval (a Wald interval on the 2x2 table with 1/2 added to each cell), which
    keeps its width when every episode agrees; partial credit: a Wald interval on the per-episode differences.
    One episode gives no interval (None)."""
    a, b = np.asarray(a_B, np.float64), np.asarray(b_B, np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ComparisonError(f"paired comparison needs two equal, non-empty episode vectors; got {a.shape}, {b.shape}")
    d = b - a
    n = d.size
    out = {"episodes": n, "a": float(a.mean()), "b": float(b.mean()), "diff": float(d.mean()), "diff95": None}
    if np.all(np.isin(a, (0.0, 1.0))) and np.all(np.isin(b, (0.0, 1.0))):
        n01, n10 = int(np.sum((a == 0) & (b == 1))), int(np.sum((a == 1) & (b == 0)))
        out.update(only_b=n01, only_a=n10, mcnemar_p=mcnemar_exact(n01, n10))
        if n > 1:
            m, p01, p10 = n + 2.0, (n01 + 0.5) / (n + 2.0), (n10 + 0.5) / (n + 2.0)
            centre = p01 - p10
            half = z * math.sqrt(max(p01 + p10 - centre ** 2, 0.0) / m)
            out["diff95"] = [max(-1.0, centre - half), min(1.0, centre + half)]
    elif n > 1:
        half = z * d.std(ddof=1) / math.sqrt(n)
        out["diff95"] = [float(d.mean() - half), float(d.mean() + half)]
    return out


def load_report(path) -> dict:
    path = Path(path)
    if path.is_dir():
        path = path / "report.json"
    if not path.exists():
        raise ComparisonError(f"{path}: no such report (evaluate.py writes OUT/report.json)")
    report = json.loads(path.read_text())
    if not report.get("complete", True):
        raise ComparisonError(f"{path}: an incomplete evaluation ({report.get('episodes_done')} of "
                              f"{report['episodes']} episodes); finish it first")
    if "per_episode" not in report:
        raise ComparisonError(f"{path}: the report has no per-episode results; evaluate it again with this version")
    report["path"] = str(path)
    return report


def compare_reports(ra: dict, rb: dict) -> list[dict]:
    """Every run of report a against every run of report b, on their shared episodes."""
    # A different horizon (--steps) would read as a difference between the policies.
    diffs = [f"{k} {ra.get(k)!r} != {rb.get(k)!r}" for k in ("task", "seed", "episodes", "steps")
             if ra.get(k) != rb.get(k)]
    ins_a, ins_b = ra["per_episode"].get("instruction"), rb["per_episode"].get("instruction")
    if not diffs and ins_a is not None and ins_b is not None and ins_a[0] != ins_b[0]:
        diffs.append("the episodes' instructions differ (the resets changed between the two versions)")
    if diffs:
        raise ComparisonError(f"{ra['path']} and {rb['path']} are not the same episodes: " + "; ".join(diffs))
    rows = []
    for i, run_a in enumerate(ra["runs"]):
        for j, run_b in enumerate(rb["runs"]):
            rows.append({"run_a": run_a, "run_b": run_b,
                         **paired(ra["per_episode"]["success"][i], rb["per_episode"]["success"][j])})
    return rows


def format_rows(task: str, rows: list[dict]) -> str:
    lines = [f"| {task}: a | b | episodes | a | b | b - a (95%) | only a / only b | McNemar p |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        interval = "" if r["diff95"] is None else f" [{100 * r['diff95'][0]:+.1f}, {100 * r['diff95'][1]:+.1f}]"
        disc = f"{r['only_a']} / {r['only_b']}" if "mcnemar_p" in r else "-"
        p = f"{r['mcnemar_p']:.3g}" if "mcnemar_p" in r else "-"
        lines.append(f"| {r['run_a']} | {r['run_b']} | {r['episodes']} | {100 * r['a']:.1f}% | {100 * r['b']:.1f}% "
                     f"| {100 * r['diff']:+.1f}{interval} | {disc} | {p} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ditjax.compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", help="report.json (or its folder) of the baseline")
    p.add_argument("b", help="report.json (or its folder) to compare against it")
    p.add_argument("--json", type=Path, default=None, help="also write the comparison here")
    args = p.parse_args(argv)
    ra, rb = load_report(args.a), load_report(args.b)
    rows = compare_reports(ra, rb)
    print(format_rows(ra["task"], rows))
    if args.json:
        from ditjax.evaluation import save_json
        save_json(args.json, {"a": ra["path"], "b": rb["path"], "task": ra["task"], "seed": ra["seed"],
                              "rows": rows})
    return 0


if __name__ == "__main__":
    from ditjax.errors import run_main
    sys.exit(run_main(main))
