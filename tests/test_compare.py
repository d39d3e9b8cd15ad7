"""Paired comparison of two evaluation reports: McNemar's exact test, the paired interval, the checks."""

import json
import math

import numpy as np
import pytest

from ditjax import compare
from ditjax.errors import run_main


def test_mcnemar_exact_values():
    # 10 episodes only b solves, 2 only a: 2 * P(Bin(12, 1/2) <= 2) = 2 * (1 + 12 + 66) / 4096
    assert compare.mcnemar_exact(10, 2) == pytest.approx(158 / 4096)
    assert compare.mcnemar_exact(2, 10) == compare.mcnemar_exact(10, 2)
    assert compare.mcnemar_exact(5, 0) == pytest.approx(2 / 32)
    assert compare.mcnemar_exact(7, 7) == 1.0 and compare.mcnemar_exact(0, 0) == 1.0
    # thousands of discordant episodes (2 ** n past a float's range): the normal approximation's value
    z = (500.5 - 550) / np.sqrt(1100 / 4)
    assert compare.mcnemar_exact(500, 600) == pytest.approx(2 * 0.5 * math.erfc(-z / np.sqrt(2)), rel=0.02)
    assert compare.mcnemar_exact(5000, 4000) < 1e-20 and compare.mcnemar_exact(600, 600) == 1.0


def test_paired_counts_and_interval():
    a = np.array([1, 1, 0, 0, 1, 0, 0, 0])
    b = np.array([1, 0, 1, 1, 1, 1, 0, 1])
    r = compare.paired(a, b)
    assert (r["only_a"], r["only_b"]) == (1, 4) and r["a"] == 3 / 8 and r["b"] == 6 / 8
    # Agresti-Min: 1/2 added to each cell of the 2x2 table (n = 10), then Wald
    p01, p10 = 4.5 / 10, 1.5 / 10
    half = 1.959964 * np.sqrt((p01 + p10 - (p01 - p10) ** 2) / 10)
    assert r["diff"] == pytest.approx(3 / 8) and r["diff95"] == pytest.approx([0.3 - half, 0.3 + half])
    assert r["mcnemar_p"] == pytest.approx(compare.mcnemar_exact(4, 1))
    agree = compare.paired([0, 0, 0], [1, 1, 1])["diff95"]  # no spread in the differences, still an interval
    assert agree[1] == 1.0 and 0.0 < agree[0] < 0.5
    assert compare.paired([1], [0])["diff95"] is None  # one episode: no interval (not +-inf, which JSON lacks)
    partial = compare.paired([0.0, 1 / 3, 1.0], [1 / 3, 1 / 3, 1.0])  # sushi-cut credit: no McNemar
    assert "mcnemar_p" not in partial and partial["diff"] == pytest.approx(1 / 9)
    d = np.array([1 / 3, 0.0, 0.0])
    half = 1.959964 * d.std(ddof=1) / np.sqrt(3)
    assert partial["diff95"] == pytest.approx([1 / 9 - half, 1 / 9 + half])
    with pytest.raises(compare.ComparisonError, match="equal"):
        compare.paired([1, 0], [1, 0, 1])


def _report(path, success, *, seed=0, complete=True, runs=("runs/x",), instruction=None, steps=400):
    path.mkdir(parents=True, exist_ok=True)
    instruction = [[0] * len(success[0])] * len(success) if instruction is None else instruction
    rep = {"task": "aloha_insertion", "seed": seed, "episodes": len(success[0]), "runs": list(runs), "steps": steps,
           "complete": complete, "episodes_done": len(success[0]),
           "per_episode": {"success": success, "instruction": instruction}}
    (path / "report.json").write_text(json.dumps(rep))
    return path


def test_cli_table_json_and_refusals(tmp_path, capsys):
    a = _report(tmp_path / "a", [[1, 0, 0, 1, 0, 0]])
    b = _report(tmp_path / "b", [[1, 1, 1, 1, 0, 1], [0, 0, 0, 1, 0, 0]], runs=("runs/y", "runs/z"))
    assert compare.main([str(a), str(b / "report.json"), "--json", str(tmp_path / "c.json")]) == 0
    table = capsys.readouterr().out
    assert "| runs/x | runs/y | 6 | 33.3% | 83.3% | +50.0" in table and "| runs/x | runs/z |" in table
    rows = json.loads((tmp_path / "c.json").read_text())["rows"]
    assert [(r["only_a"], r["only_b"]) for r in rows] == [(0, 3), (1, 0)]
    other_seed = _report(tmp_path / "s1", [[1, 0, 0, 1, 0, 0]], seed=1)
    assert run_main(compare.main, [str(a), str(other_seed)]) == 2
    assert "not the same episodes: seed 0 != 1" in capsys.readouterr().err
    shorter = _report(tmp_path / "h", [[1, 0, 0, 1, 0, 0]], steps=300)  # a horizon cut reads as a worse policy
    with pytest.raises(compare.ComparisonError, match="steps 400 != 300"):
        compare.main([str(a), str(shorter)])
    partial = _report(tmp_path / "p", [[1, 0, 0, 1, 0, 0]], complete=False)
    with pytest.raises(compare.ComparisonError, match="incomplete"):
        compare.main([str(a), str(partial)])
    other_resets = _report(tmp_path / "r", [[1, 0, 0, 1, 0, 0]], instruction=[[0, 1, 0, 0, 0, 0]])
    with pytest.raises(compare.ComparisonError, match="instructions differ"):
        compare.main([str(a), str(other_resets)])
    (tmp_path / "started").mkdir()  # evaluate.py's placeholder before its first episodes: incomplete, not stale
    (tmp_path / "started" / "report.json").write_text(json.dumps(
        {"task": "aloha_insertion", "episodes": 6, "episodes_done": 0, "complete": False, "seed": 0, "runs": []}))
    with pytest.raises(compare.ComparisonError, match="incomplete evaluation \\(0 of 6"):
        compare.main([str(a), str(tmp_path / "started")])
    with pytest.raises(compare.ComparisonError, match="no such report"):
        compare.main([str(a), str(tmp_path / "missing")])
