"""benchmarks/harness.py with fake workers (no JAX): waves, timing in series, the setup limits."""

import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import harness  # noqa: E402

# A worker whose setup sleeps spec["setup_s"], then whose timed region reports when it ran.
_WORKER = f"""
import sys, time
sys.path.insert(0, {str(ROOT / "benchmarks")!r})
import harness

def setup(spec):
    time.sleep(spec["setup_s"])
    if spec.get("fail"):
        raise RuntimeError("setup failed on purpose")
    def timed():
        t0 = time.time()
        time.sleep(0.2)
        return {{"start": t0, "stop": time.time()}}
    return timed

harness.serve(setup)
"""


def _cases(tmp_path, setups):
    script = tmp_path / "worker.py"
    script.write_text(_WORKER)
    return [harness.Case(f"c{i}", str(script), {"setup_s": s}, mem=0.1) for i, s in enumerate(setups)]


def test_cases_compile_together_and_run_one_at_a_time(tmp_path):
    t0 = time.monotonic()
    res = harness.run(_cases(tmp_path, [1.0, 1.0, 1.0]), log_dir=tmp_path / "logs", max_parallel=3)
    assert [r["case"] for r in res] == ["c0", "c1", "c2"] and all("error" not in r for r in res)
    assert time.monotonic() - t0 < 3 * 1.0 + 3 * 0.2 + 2.5      # the three setups overlapped
    for a, b in zip(res, res[1:]):
        assert a["stop"] <= b["start"]                          # no timed region overlaps another


def test_end_of_call_cuts_the_setup_wait_and_keeps_time_for_timing(tmp_path):
    t0 = time.monotonic()
    res = harness.run(_cases(tmp_path, [0.2, 30.0]), log_dir=tmp_path / "logs", max_parallel=2,
                      setup_timeout=60, end=t0 + 6.0, reserve_s=1.0)
    took = time.monotonic() - t0
    assert "error" not in res[0]
    assert res[1]["error"].startswith("not ready after 4 s")   # 6 s to the end, minus 1 s per case
    assert took < 8.0


def test_the_suite_lets_setup_run_to_the_calls_end_unless_a_setup_timeout_is_given(tmp_path):
    import argparse
    import suite
    p = argparse.ArgumentParser()
    suite.add_harness_args(p)
    assert suite.harness_kwargs(p.parse_args(["--end-s", "380"]))["setup_timeout"] == float("inf")
    assert suite.harness_kwargs(p.parse_args([]))["setup_timeout"] == suite.DEFAULT_SETUP_TIMEOUT_S
    assert suite.harness_kwargs(p.parse_args(["--end-s", "380", "--setup-timeout", "90"]))["setup_timeout"] == 90
    with pytest.raises(ValueError, match="needs an end"):
        harness.run(_cases(tmp_path, [0.1]), log_dir=tmp_path / "logs", setup_timeout=float("inf"))
    res = harness.run(_cases(tmp_path, [0.2]), log_dir=tmp_path / "logs", setup_timeout=float("inf"),
                      end=time.monotonic() + 30.0, reserve_s=1.0)
    assert "error" not in res[0]


def test_a_worker_that_fails_in_setup_is_reported_as_such(tmp_path):
    cases = _cases(tmp_path, [0.1, 0.1])
    cases[1].spec["fail"] = True
    res = harness.run(cases, log_dir=tmp_path / "logs", max_parallel=2, setup_timeout=20)
    assert "error" not in res[0]
    assert res[1]["error"].startswith("exited during setup") and "setup failed on purpose" in res[1]["error"]


def test_waves_respect_parallel_and_memory():
    cases = [harness.Case(f"c{i}", "x.py", {}, mem=m) for i, m in enumerate([0.5, 0.4, 0.3, 0.1, 0.1])]
    assert [[c.name for c in w] for w in harness.waves(cases, 3, 0.9)] == [["c0", "c1"], ["c2", "c3", "c4"]]
    assert [len(w) for w in harness.waves(cases, 2, 10.0)] == [2, 2, 1]


def test_suite_case_selection_refuses_a_pattern_that_matches_nothing():
    import suite
    todo = suite.cases(["train", "latency", "profile", "rollout"], ".ref/dit-policy", "aloha_transfer_cube", 20)
    names = [c.name for c in todo]
    assert len(names) == len(set(names))                        # groups share cases by name, each kept once
    picked = [c.name for c in suite.select(todo, ["roll_policy_*_q10", "train_ref_f32"])]
    assert picked == ["peak", "train_ref_f32", "roll_policy_1_q10", "roll_policy_64_q10", "roll_policy_1024_q10",
                      "roll_policy_4096_q10"]
    with pytest.raises(SystemExit, match="--cases roll_policy_1024: no such case"):
        suite.select(todo, ["train_ours_bf16", "roll_policy_1024"])   # the old name, before q1/q10 split


def test_rollout_table_compares_each_row_with_the_sequential_loop_at_its_query_rate(tmp_path):
    import suite
    rows = [{"mode": "physics", "worlds": 64, "steps_s": 600.0, "ms_per_step": 1.0},
            {"mode": "physics+render+policy q=1", "q": 1, "worlds": 64, "steps_s": 300.0, "ms_per_step": 1.0,
             "policy_tflops": 62.4},
            {"mode": "physics+render+policy q=10", "q": 10, "worlds": 64, "steps_s": 900.0, "ms_per_step": 1.0},
            {"mode": "sequential C loop + policy q=1", "q": 1, "worlds": 1, "steps_s": 30.0, "ms_per_step": 33.0},
            {"mode": "sequential C loop + policy q=10", "q": 10, "worlds": 1, "steps_s": 90.0, "ms_per_step": 11.0}]
    suite.write_tables([{"bf16_tflops": 624.0}, {"rows": rows, "query_gflop": 56.2}], tmp_path)
    table = (tmp_path / "rollout.md").read_text()
    lines = {ln.split("|")[1].strip(): ln for ln in table.splitlines() if ln.startswith("| ")}
    cells = {k: [c.strip() for c in v.strip().strip("|").split("|")] for k, v in lines.items()}
    col = cells["mode"].index("x sequential")
    ratio = {k: float(v[col]) for k, v in cells.items() if k not in ("mode", "---")}
    assert ratio == {"physics": 20.0, "physics+render+policy q=1": 10.0, "physics+render+policy q=10": 10.0,
                     "sequential C loop + policy q=1": 1.0, "sequential C loop + policy q=10": 1.0}
    assert "XLA memory analysis GiB" in cells["mode"] and "allocator peak GiB" in cells["mode"]
    assert "| 0.1 |" in lines["physics+render+policy q=1"]          # 62.4 of the 624 TFLOP/s measured in the call


def test_back_to_back_timing_syncs_once_per_block_and_reports_time_per_call():
    import common
    calls, syncs = [], []

    def fn():
        time.sleep(0.01)
        calls.append(time.perf_counter())
        return len(calls)
    per_call = common.time_back_to_back(fn, 5, warmup=2, sync=syncs.append, blocks=3)
    assert len(calls) == 2 + 3 * 5
    assert syncs == [2, 7, 12, 17]               # after the warm-up, then once at the end of each block
    assert 0.01 <= per_call < 0.05


def test_train_table_compares_back_to_back_times_with_the_reference_too(tmp_path):
    import suite
    rows = [{"bf16_tflops": 600.0},
            {"impl": "reference", "preset": "dit_release", "dtype": "bf16_compile", "ms": 60.0, "ms_b2b": 50.0},
            {"impl": "ditjax", "preset": "dit_release", "dtype": "bf16", "ms": 30.0, "ms_b2b": 40.0, "gflop": 9000.0}]
    suite.write_tables(rows, tmp_path)
    ours = next(ln for ln in (tmp_path / "train_step.md").read_text().splitlines() if ln.startswith("| ditjax"))
    cells = [c.strip() for c in ours.strip("|").split("|")]
    assert cells[10:13] == ["2", "40", "1.25"]   # x ref best (synced), ms back to back, x ref best back to back
    assert cells[8] == "0.5"                     # MFU: 9 TFLOP in 30 ms of a 600 TFLOP/s card


def test_suite_dumps_the_optimised_hlo_only_for_cases_that_ask(tmp_path, monkeypatch):
    import gzip

    import suite

    class Compiled:
        def as_text(self):
            return "HloModule jit_sample\nfused_computation.1 {}\n"
    monkeypatch.setenv("SUITE_HLO_DIR", str(tmp_path / "hlo"))
    suite._dump_hlo({"kind": "latency"}, Compiled())                       # no dump_hlo: nothing written
    assert not (tmp_path / "hlo").exists()
    suite._dump_hlo({"kind": "latency", "dump_hlo": "roll_query_1024"}, Compiled())
    with gzip.open(tmp_path / "hlo" / "roll_query_1024.hlo.txt.gz", "rt") as f:
        assert f.read() == Compiled().as_text()
    names = [c.name for c in suite.cases(["rollout"], None, "aloha_transfer_cube", 20) if c.spec.get("dump_hlo")]
    assert names == ["roll_query_1024"]


def test_suite_attention_variants_set_the_process_switches(monkeypatch):
    import suite
    from ditjax import nn
    monkeypatch.setattr(nn, "ATTENTION_IMPLEMENTATION", "auto")
    monkeypatch.setattr(nn, "CUDNN_SEPARATE_QKV", True)
    suite._apply_variant({"attention": "xla"})                  # XLA's attention is None to jax
    assert nn.ATTENTION_IMPLEMENTATION is None and nn.CUDNN_SEPARATE_QKV
    suite._apply_variant({"attention": "cudnn", "cudnn_fused_qkv": True})
    assert nn.ATTENTION_IMPLEMENTATION == "cudnn" and not nn.CUDNN_SEPARATE_QKV
    names = {c.name: c.spec for c in suite.cases(["rollout"], None, "aloha_transfer_cube", 20)}
    assert names["roll_query_1024_xla"]["attention"] == "xla"
    assert "attention" not in names["roll_query_1024"]         # the default ("auto") is the main row
    assert names["roll_policy_1024_q1_xla"]["attention"] == "xla"


def test_latency_case_checks_its_attention_against_xlas_and_restores_the_switch(monkeypatch):
    """On the GPU the check compares cuDNN's attention ("auto" at rollout batches) with XLA's on the same inputs. On
    the CPU "auto" is XLA's, so the same mechanism must give identical actions, with the decoder's gates opened so
    that attention matters."""
    import suite
    from ditjax import nn
    monkeypatch.setattr(nn, "ATTENTION_IMPLEMENTATION", "auto")
    timed = suite.setup_latency_ours(dict(kind="latency_ours", preset="tiny", image=32, batch=2, dtype="bf16",
                                          variant="check", check_attention=True, iters=2, precast=True))
    assert nn.ATTENTION_IMPLEMENTATION == "auto"            # set back after the XLA reference was traced
    row = timed()
    assert row["max_abs_diff_vs_xla"] == 0.0 and row["mean_abs_diff_vs_xla"] == 0.0
    assert row["max_abs_xla"] > 0.1                         # open gates: the actions are not the zero of init



def test_suite_gelu_and_pallas_ffn_variants_compute_the_same_ffn(monkeypatch):
    """The query's GELU variants change how the decoder's FFN is computed, not what: the sigmoid form is the same
    function, and the Pallas kernels (fc1 + GELU; GELU inside fc2), run in Pallas' interpreter on the CPU, give
    the same output."""
    import jax
    import mlp_epilogue
    import numpy as np
    import suite
    from ditjax import dit_decoder, nn
    original = dit_decoder.ffn
    monkeypatch.setattr(nn, "gelu_tanh", nn.gelu_tanh)      # both set back after the test
    monkeypatch.setattr(dit_decoder, "ffn", original)
    ran = []
    for name in ("fc1_gelu_pallas", "gelu_fc2_pallas"):     # count the kernels' calls
        fn = getattr(mlp_epilogue, name)
        monkeypatch.setattr(mlp_epilogue, name, lambda *a, _f=fn, _n=name, **k: ran.append(_n) or _f(*a, **k))
    tiles = suite.PALLAS_FFN_TILES.values()
    width = max(max(t["bn"], t["bk"]) for t in tiles)        # widths that divide into both kernels' tiles
    params = dit_decoder.ffn_init(jax.random.key(0), width, width)
    x = jax.random.normal(jax.random.key(1), (2, 64, width))  # 128 rows: whole row tiles
    keys = (jax.random.key(2), jax.random.key(3))
    ref = original(params, x, rate=0.0, keys=keys, train=False)
    tanh_gelu = nn.gelu_tanh
    suite._apply_variant({"gelu": "sigmoid"})
    assert nn.gelu_tanh is not tanh_gelu
    grid = jax.numpy.linspace(-12.0, 12.0, 4001)
    np.testing.assert_allclose(nn.gelu_tanh(grid), tanh_gelu(grid), rtol=1e-5, atol=1e-6)
    got16 = nn.gelu_tanh(grid.astype(jax.numpy.bfloat16)).astype(jax.numpy.float32)  # bf16: within its rounding
    np.testing.assert_allclose(got16, tanh_gelu(grid), rtol=2 ** -6, atol=2 ** -7)
    np.testing.assert_allclose(original(params, x, rate=0.0, keys=keys, train=False), ref, atol=2e-5)
    monkeypatch.setattr(nn, "gelu_tanh", tanh_gelu)
    for variant, kernel in (("pallas_fc1", "fc1_gelu_pallas"), ("pallas_fc2", "gelu_fc2_pallas")):
        dit_decoder.ffn = original
        suite._apply_variant({"ffn": variant})
        np.testing.assert_allclose(dit_decoder.ffn(params, x, rate=0.0, keys=keys, train=False), ref, atol=1e-4)
        assert ran[-1] == kernel
        # rows that do not fill a tile, and training with dropout, take the original path: equal to the last bit
        n_ran, odd = len(ran), x[:, :10]
        np.testing.assert_array_equal(dit_decoder.ffn(params, odd, rate=0.0, keys=keys, train=False),
                                      original(params, odd, rate=0.0, keys=keys, train=False))
        np.testing.assert_array_equal(dit_decoder.ffn(params, x, rate=0.1, keys=keys, train=True),
                                      original(params, x, rate=0.1, keys=keys, train=True))
        assert len(ran) == n_ran
    names = {c.name: c.spec for c in suite.cases(["rollout"], None, "aloha_transfer_cube", 20)}
    assert names["roll_query_1024_gelu_sigmoid"]["gelu"] == "sigmoid"
    assert names["roll_query_1024_pallas_fc1"]["ffn"] == "pallas_fc1"
    assert names["roll_query_1024_pallas_fc2"]["ffn"] == "pallas_fc2"


def test_mlp_epilogue_runs_chosen_variants_and_dumps_their_hlo(tmp_path):
    """`--only` picks variants by pattern (an unknown one is refused with the list); `--dump-hlo` hands XLA a dump
    folder before the backend starts (a subprocess: the flag must not leak into this one)."""
    import subprocess
    script = str(Path(__file__).resolve().parents[1] / "benchmarks" / "mlp_epilogue.py")
    run = subprocess.run([sys.executable, script, "--out", str(tmp_path / "out"), "--rows", "128", "--iters", "1",
                          "--only", "f32 t*", "--dump-hlo", str(tmp_path / "hlo")], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    table = (tmp_path / "out" / "mlp_epilogue.md").read_text()
    assert "| f32 throughout |" in table and "bf16 (ditjax)" not in table and "pallas" not in table
    assert any(p.name.endswith("before_optimizations.txt") for p in (tmp_path / "hlo").iterdir())
    bad = subprocess.run([sys.executable, script, "--out", str(tmp_path / "o2"), "--only", "nothing*"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "no such variant" in bad.stderr and "f32 throughout" in bad.stderr
