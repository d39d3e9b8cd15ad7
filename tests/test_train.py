"""Training loop: exact resume, NaN guard, signals, checkpoints, sharded == single-device, CLI outputs."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import ditjax
from ditjax import checkpoint as ckpt_lib
from ditjax import train as train_lib
from ditjax.data import Episode, load_dataset, write_episode

ROOT = Path(__file__).resolve().parents[1]
CAMS = ("cam_a", "cam_b")
IMAGE = (32, 32)
CHUNK = 4


def make_episodes(folder: Path, n=3, steps=16, seed=0):
    rng = np.random.default_rng(seed)
    for e in range(n):
        t = np.linspace(0, 1, steps, dtype=np.float32)[:, None]
        proprio = np.concatenate([np.sin(3 * t + e), np.cos(2 * t), t, t ** 2], axis=1).astype(np.float32)
        actions = np.concatenate([np.sin(3 * t + e + 0.1), np.cos(2 * t + 0.1), t], axis=1).astype(np.float32)
        images = {c: rng.integers(0, 255, (steps, *IMAGE, 3), dtype=np.uint8) for c in CAMS}
        write_episode(folder / f"episode_{e:06d}.mcap",
                      Episode(images=images, proprio=proprio, actions=actions, task="toy", instruction="do it",
                              fps=50.0, robot="toy", success=1.0), image_codec="png")


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("demos")
    make_episodes(d)
    return d


@pytest.fixture(scope="module")
def dataset(data_dir):
    return load_dataset(data_dir, image_size=IMAGE, chunk=CHUNK)


def tiny_cfg():
    return ditjax.PolicyConfig.preset("tiny", cameras=CAMS, image_size=IMAGE, proprio_dim=4, action_dim=3,
                                      chunk=CHUNK)


@pytest.fixture(scope="module")
def policy():
    return ditjax.make_policy(tiny_cfg())


def tcfg(**kw):
    base = dict(steps=6, batch_size=4, warmup_steps=2, save_every=3, log_every=2, lr=1e-3)
    base.update(kw)
    return train_lib.TrainConfig(**base)


def leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def test_resume_reproduces_uninterrupted_run_bit_for_bit(policy, dataset, tmp_path):
    full = train_lib.fit(policy, dataset, tcfg(), tmp_path / "full", meta={}, progress=False)
    train_lib.fit(policy, dataset, tcfg(), tmp_path / "split", meta={}, progress=False, max_steps_this_run=3)
    assert ckpt_lib.load_meta(tmp_path / "split")["step"] == 3
    resumed = train_lib.fit(policy, dataset, tcfg(), tmp_path / "split", meta={}, progress=False, resume=True)
    assert int(resumed.step) == int(full.step) == 6
    assert leaves_equal(full.params, resumed.params)
    assert leaves_equal(full.opt_state, resumed.opt_state)
    # and the update actually changed the parameters
    init = train_lib.init_state(policy, tcfg(), jax.random.split(jax.random.PRNGKey(0))[0])
    assert not leaves_equal(init.params, full.params)
    # the metrics log of the resumed run is continuous and ends at the last step
    steps = [r["step"] for r in map(json.loads, (tmp_path / "split" / "metrics.jsonl").read_text().splitlines())]
    assert steps == sorted(steps) and steps[-1] == 6 and len(set(steps)) == len(steps)


def test_nan_loss_stops_after_saving_last_good_state(policy, dataset, tmp_path):
    calls = {"n": 0}

    def poison(batch):
        calls["n"] += 1
        if calls["n"] == 3:  # the batch of step 2
            batch = dict(batch, proprio=np.full_like(batch["proprio"], np.nan))
        return batch

    with pytest.raises(train_lib.NonFiniteLossError, match="at step 2"):
        train_lib.fit(policy, dataset, tcfg(save_every=100), tmp_path / "nan", meta={}, progress=False,
                      batch_transform=poison)
    template = train_lib.init_state(policy, tcfg(), jax.random.PRNGKey(0))
    state, meta = train_lib.restore_state(tmp_path / "nan", template)
    assert meta["step"] in (2, 3)  # step 2 was skipped; a later good step may have run before the check
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(state.params))


def test_sigterm_saves_and_stops(policy, dataset, tmp_path):
    def send_term(params, step):  # the periodic-eval hook runs in the loop's thread, after step `step`
        if step == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return {}

    state = train_lib.fit(policy, dataset, tcfg(save_every=100, eval_every=1), tmp_path / "term",
                          meta={"note": "x"}, progress=False, evaluate=send_term)
    assert int(state.step) == 2
    meta = ckpt_lib.load_meta(tmp_path / "term")
    assert meta["step"] == 2 and meta["note"] == "x"


def test_best_evaluation_is_kept_apart_and_survives_resume(policy, dataset, tmp_path):
    successes = {1: 0.2, 2: 0.5, 3: 0.4, 4: 0.3, 5: 0.5, 6: 0.1}
    seen = {}

    def evaluate(params, step):
        seen[step] = jax.device_get(params)
        return {"success": successes[step], "progress": 0.0, "reached/grasp": min(1.0, successes[step] + 0.3)}

    run = tmp_path / "best_run"
    state = train_lib.fit(policy, dataset, tcfg(steps=4, eval_every=1, save_every=0, keep_checkpoints=1), run,
                          meta={"note": "x"}, progress=False, evaluate=evaluate)
    template = {"params": jax.eval_shape(policy.init, jax.random.PRNGKey(0))}

    def best_params():
        return ckpt_lib.unflatten_like(template["params"], ckpt_lib.load_arrays(run / "best"), "params")
    meta = ckpt_lib.load_meta(run / "best")
    assert meta["step"] == 2 and meta["eval"]["success"] == 0.5 and meta["note"] == "x"
    assert leaves_equal(best_params(), seen[2]) and not leaves_equal(best_params(), state.params)
    assert ckpt_lib.resolve(run).name == "ckpt_00000004"  # the run's own checkpoints are not the best one
    curve = run / train_lib.EVAL_CURVE  # the periodic successes plotted against the step
    import cv2
    img = cv2.imread(str(curve))
    assert img.shape == (480, 800, 3) and (img == (200, 60, 20)).all(axis=-1).sum() > 50  # success's colour
    assert (img == (20, 120, 220)).all(axis=-1).sum() > 50  # the stage's share, the second series
    # resumed: a tie (step 5) replaces it, a worse result (step 6) does not
    train_lib.fit(policy, dataset, tcfg(steps=6, eval_every=1, save_every=0, keep_checkpoints=1), run,
                  meta={"note": "x"}, progress=False, evaluate=evaluate, resume=True)
    assert ckpt_lib.load_meta(run / "best")["step"] == 5 and leaves_equal(best_params(), seen[5])
    assert [p.name for p in (run / "best").glob("ckpt_*")] == ["ckpt_00000005"]


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    tree = {"params": {"a": np.arange(3, dtype=np.float32), "b": [np.ones((2, 2), np.float32)]}}
    ckpt_lib.save(tmp_path, 1, tree, {"x": 1})
    (loaded,), meta = [ckpt_lib.load(tmp_path, tree)[0]["params"]], ckpt_lib.load_meta(tmp_path)
    assert leaves_equal(loaded, tree["params"]) and meta["step"] == 1

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(ckpt_lib, "save_file", boom)
    with pytest.raises(OSError):
        ckpt_lib.save(tmp_path, 2, tree, {"x": 2})
    assert ckpt_lib.load_meta(tmp_path)["step"] == 1  # the previous checkpoint is intact and still latest
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]
    with pytest.raises(ckpt_lib.CheckpointError, match="missing"):
        ckpt_lib.load(tmp_path, {"params": {"a": np.zeros(3, np.float32), "c": np.zeros(1, np.float32)}})
    with pytest.raises(ckpt_lib.CheckpointError, match="shape"):
        ckpt_lib.load(tmp_path, {"params": {"a": np.zeros(4, np.float32), "b": [np.ones((2, 2), np.float32)]}})


def test_checkpoint_resave_dtype_check_and_torn_metrics(tmp_path, monkeypatch):
    tree = {"params": {"a": np.arange(3, dtype=np.float32)}}
    run = tmp_path / "run"
    ckpt_lib.save(run, 5, tree, {"v": 1}, keep=1)
    (run / ".tmp_ckpt_00000004_x").mkdir()  # left by a killed save
    real_replace = os.replace

    def killed_on_swap(src, dst):  # the re-save dies after setting the old copy aside
        if Path(src).name.startswith(".tmp_ckpt_"):
            raise KeyboardInterrupt
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", killed_on_swap)
    with pytest.raises(KeyboardInterrupt):
        ckpt_lib.save(run, 5, {"params": {"a": np.zeros(3, np.float32)}}, {"v": 2}, keep=1)
    monkeypatch.setattr(os, "replace", real_replace)
    assert ckpt_lib.load_meta(run)["v"] == 1  # the old copy was put back
    # a hard kill in the same place (no handler ran) leaves the old copy aside, where `resolve` finds it
    real_replace(run / "ckpt_00000005", run / f"{ckpt_lib.REPLACED}ckpt_00000005")
    assert ckpt_lib.load_meta(run)["v"] == 1
    ckpt_lib.save(run, 5, {"params": {"a": np.zeros(3, np.float32)}}, {"v": 2}, keep=1)
    assert ckpt_lib.load_meta(run)["v"] == 2 and sorted(p.name for p in run.iterdir()) == ["ckpt_00000005", "latest"]
    # the same hard kill, then a save of a later step: the set-aside copy is not left behind for ever
    real_replace(run / "ckpt_00000005", run / f"{ckpt_lib.REPLACED}ckpt_00000005")
    ckpt_lib.save(run, 6, {"params": {"a": np.ones(3, np.float32)}}, {"v": 3}, keep=1)
    assert ckpt_lib.load_meta(run)["v"] == 3 and sorted(p.name for p in run.iterdir()) == ["ckpt_00000006", "latest"]
    with pytest.raises(ckpt_lib.CheckpointError, match="'params/a' is float32, expected int8"):
        ckpt_lib.load(run, {"params": {"a": np.zeros(3, np.int8)}})
    import ml_dtypes  # another float width is a cast, not an error
    assert ckpt_lib.load(run, {"params": {"a": np.zeros(3, ml_dtypes.bfloat16)}})[0]["params"]["a"].dtype == ml_dtypes.bfloat16
    from ditjax.metrics_log import MetricsLog
    (run / "metrics.jsonl").write_text('{"step": 1, "loss": 0.5}\n{"step": 2, "loss": 0.4}\n{"step": 3, "lo')
    log = MetricsLog(run, start_step=2)  # a resume after a kill mid-append
    assert log.rows() == [{"step": 1, "loss": 0.5}, {"step": 2, "loss": 0.4}]


def test_failed_evaluation_saves_and_resume_and_folder_checks(policy, dataset, tmp_path, monkeypatch):
    run, saved, real_save, failing = tmp_path / "run", [], ckpt_lib.save, [True]

    def counted_save(run_dir, step, *a, **k):
        if Path(run_dir) == run:  # the run's own checkpoints, not best/
            saved.append(step)
        return real_save(run_dir, step, *a, **k)

    def evaluate(params, step):
        if step == 3 and failing[0]:
            raise RuntimeError("simulated evaluation failure")
        return {"success": 0.5}

    monkeypatch.setattr(ckpt_lib, "save", counted_save)
    cfg = tcfg(steps=4, save_every=2, eval_every=1, keep_checkpoints=1)
    meta = {"stats": {"proprio": [0.0]}}
    with pytest.raises(RuntimeError, match="simulated"):
        train_lib.fit(policy, dataset, cfg, run, meta=meta, progress=False, evaluate=evaluate)
    assert saved == [2, 3] and ckpt_lib.load_meta(run)["step"] == 3  # the steps before the failure are kept
    with pytest.raises(train_lib.RunFolderError, match="holds another run's checkpoints"):
        train_lib.fit(policy, dataset, cfg, run, meta=meta, progress=False)  # a fresh run would overwrite it
    for other, named in ((dict(ema=0.5), "ema 0.0 -> 0.5"), (dict(batch_size=2), "batch_size 4 -> 2"),
                         (dict(seed=3), "seed 0 -> 3")):
        with pytest.raises(train_lib.RunFolderError, match=named):
            train_lib.fit(policy, dataset, tcfg(steps=4, save_every=2, keep_checkpoints=1, **other), run, meta=meta,
                          progress=False, resume=True)
    with pytest.raises(train_lib.RunFolderError, match="stats differs"):
        train_lib.fit(policy, dataset, cfg, run, meta={"stats": {"proprio": [1.0]}}, progress=False, resume=True)
    failing[0] = False
    state = train_lib.fit(policy, dataset, cfg, run, meta=meta, progress=False, evaluate=evaluate, resume=True)
    assert int(state.step) == 4 and saved == [2, 3, 4]  # step 4 saved once (save_every and the end coincide)
    train_lib._prepare_run_folder(run, overwrite=True)  # --overwrite: the old run's files go, evaluations stay
    assert not (run / "metrics.jsonl").exists() and ckpt_lib.LATEST not in {p.name for p in run.iterdir()}
    assert not list(run.glob("ckpt_*")) and not (run / train_lib.BEST).exists()


SHARD_SCRIPT = textwrap.dedent("""
    import os, sys, json
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    sys.path.insert(0, sys.argv[1])
    import jax, numpy as np
    import ditjax
    from ditjax import train as T
    from tests.test_train import tiny_cfg, CAMS, IMAGE, CHUNK
    assert len(jax.devices()) == 4, jax.devices()
    policy = ditjax.make_policy(tiny_cfg())
    cfg = T.TrainConfig(steps=10, batch_size=8, warmup_steps=1, augment=True)
    rng = np.random.default_rng(0)
    batch = {"images": {c: rng.integers(0, 255, (8, *IMAGE, 3), dtype=np.uint8) for c in CAMS},
             "proprio": rng.normal(size=(8, 4)).astype(np.float32),
             "actions": rng.normal(size=(8, CHUNK, 3)).astype(np.float32),
             "action_mask": np.ones((8, CHUNK), bool)}
    out = {}
    for n in (1, 4):
        mesh = T.make_mesh(jax.devices()[:n])
        state = T.replicate(T.init_state(policy, cfg, jax.random.PRNGKey(0)), mesh)
        step = T.jit_train_step(T.make_train_step(policy, cfg, jax.random.PRNGKey(1)), mesh)
        losses = []
        for i in range(3):
            state, m = step(state, T.shard_batch(batch, mesh))
            losses.append(float(m["loss"]))
        leaf = np.asarray(jax.tree_util.tree_leaves(state.params)[0]).ravel()[:8].tolist()
        out[n] = {"losses": losses, "leaf": leaf,
                  "sharded": str(T.shard_batch(batch, mesh)["proprio"].sharding.spec)}
    print("RESULT" + json.dumps(out))
""")


def test_four_simulated_devices_match_one(tmp_path):
    script = tmp_path / "shard.py"
    script.write_text(SHARD_SCRIPT)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, str(script), str(ROOT)], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT")][-1]
    out = json.loads(line[len("RESULT"):])
    one, four = out["1"], out["4"]
    assert "data" in four["sharded"]
    np.testing.assert_allclose(one["losses"], four["losses"], rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(one["leaf"], four["leaf"], rtol=1e-4, atol=1e-6)
    assert one["losses"][0] != one["losses"][-1]


def test_cli_writes_checkpoint_metrics_and_curve(data_dir, tmp_path):
    sys.path.insert(0, str(ROOT))
    import train as train_cli
    out = tmp_path / "run"
    common = ["--data", str(data_dir), "--preset", "tiny", "--batch-size", "4", "--out", str(out), "--log-every",
              "1", "--set", "warmup_steps=1", "--no-progress", "--cache", str(tmp_path / "cache")]
    # a run with per-leaf moments (the layout of runs written before flat became the default) ...
    assert train_cli.main(common + ["--steps", "4", "--set", "flat_optimizer=false"]) == 0
    meta = ckpt_lib.load_meta(out)
    assert meta["step"] == 4 and meta["policy_config"]["cameras"] == list(CAMS)
    assert set(meta["stats"]) == {"proprio", "actions"} and meta["train_config"]["flat_optimizer"] is False
    # ... resumes without naming the layout (train.py reads it from the checkpoint), here with the data on device
    # and without repeating its batch size (the run's settings are the resume's defaults)
    assert train_cli.main([c for c in common if c not in ("--batch-size", "4")]
                          + ["--steps", "6", "--resume", "--device-data"]) == 0
    meta = ckpt_lib.load_meta(out)
    assert meta["step"] == 6 and meta["train_config"]["flat_optimizer"] is False
    assert meta["train_config"]["device_data"] is True
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    startup = [r for r in rows if "startup" in r]  # in each run's first row: where its wait before step 1 went
    assert [r["step"] for r in startup] == [1, 5] and "device_copy_s" in startup[1]["startup"]
    assert all(v > 0 for r in startup for v in r["startup"].values()) and "device_copy_s" not in startup[0]["startup"]
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6] and all(np.isfinite(r["loss"]) for r in rows)
    from ditjax.errors import run_main
    assert run_main(train_cli.main, common + ["--steps", "8", "--resume", "--batch-size", "2"]) == 2
    assert run_main(train_cli.main, common + ["--steps", "8"]) == 2  # a fresh run into it: refused
    assert ckpt_lib.load_meta(out)["step"] == 6
    assert (out / "loss_curve.png").stat().st_size > 1000
    assert not (out / train_lib.EVAL_CURVE).exists()  # no periodic evaluation, no evaluation curve
    with pytest.raises(SystemExit, match="unknown field"):
        train_cli.main(["--data", str(data_dir), "--set", "no_such_field=1"])


def test_budget_warning_names_where_the_schedule_would_stop():
    cfg = train_lib.TrainConfig(steps=1000, warmup_steps=10, lr=3e-4, max_minutes=1.0)
    msg = train_lib.budget_warning(cfg, step=100, steps_per_s=5.0, seconds_left=60.0)
    assert "step 400 of 1000" in msg and "40% of the schedule" in msg and "to 400 or less" in msg
    assert f"{train_lib._lr(cfg, 400):.2e}" in msg
    assert train_lib.budget_warning(cfg, step=100, steps_per_s=20.0, seconds_left=60.0) is None  # it finishes
    no_budget = train_lib.TrainConfig(steps=1000, max_minutes=0.0)
    assert train_lib.budget_warning(no_budget, step=100, steps_per_s=1.0, seconds_left=60.0) is None


def test_fit_warns_once_when_the_time_budget_cuts_the_schedule(policy, dataset, tmp_path, capsys):
    # ten minutes cannot cover ten million steps; the run itself stops after four steps
    state = train_lib.fit(policy, dataset, tcfg(steps=10_000_000, log_every=1, save_every=0, max_minutes=10.0),
                          tmp_path / "budget", meta={}, progress=False, max_steps_this_run=4)
    out = capsys.readouterr().out
    assert out.count("warning: at ") == 1 and "of 10000000" in out and int(state.step) == 4


# ----------------------------------------------------------------------------------------- flat optimiser

def _toy_params(seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 3)
    return {"conv": {"w": jax.random.normal(k[0], (3, 3, 2, 4))}, "dense": {"b": jnp.zeros((5,)),
            "w": jax.random.normal(k[1], (4, 5))}, "scale": jax.random.normal(k[2], ())}


def test_uniform_weight_decay_is_optax_adamw():
    """With one rate for every leaf, the per-leaf chain is optax.adamw itself: same state layout, same numbers."""
    cfg = train_lib.TrainConfig(steps=8, warmup_steps=3, lr=1e-2, weight_decay=0.1, grad_clip=0.0)
    ours, ref = train_lib.make_optimizer(cfg), optax.adamw(train_lib.learning_rate_schedule(cfg), b1=cfg.b1,
                                                            b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay)
    params = _toy_params()
    s_ours, s_ref = ours.init(params), ref.init(params)
    assert len(jax.tree_util.tree_leaves(s_ours)) == len(jax.tree_util.tree_leaves(s_ref))
    for i in range(3):
        grads = _toy_params(seed=20 + i)
        u_ours, s_ours = ours.update(grads, s_ours, params)
        u_ref, s_ref = ref.update(grads, s_ref, params)
        assert leaves_equal(u_ours, u_ref)
        params = optax.apply_updates(params, u_ours)


def test_weight_decay_groups_and_the_ema_warm_up():
    """DP's transformer recipe: the observation encoder decays at its own rate, elsewhere only kernels decay;
    DP's EMA copies the params for two updates, then warms up to its cap."""
    cfg = train_lib.TrainConfig(**train_lib.TRAIN_PRESETS["dp_transformer"])
    params = jax.eval_shape(ditjax.make_policy(ditjax.PolicyConfig.preset(
        "tiny_dp_transformer", cameras=("camera",))).init, jax.random.PRNGKey(0))
    rates = {jax.tree_util.keystr(path): r for path, r in
             jax.tree_util.tree_flatten_with_path(train_lib.weight_decay_tree(cfg, params))[0]}
    encoder = {k: r for k, r in rates.items() if k.startswith(("['tokenizers']", "['keypoints']"))}
    assert encoder and set(encoder.values()) == {1e-6}
    assert rates["['tokenizers']['camera']['stem'][0]['gn']['scale']"] == 1e-6   # the whole encoder group
    rest = {k: r for k, r in rates.items() if k not in encoder}
    kernels = {k for k in rest if k.endswith("['w']")}
    assert {rest[k] for k in kernels} == {1e-3} and {"['head']['w']", "['input_emb']['w']"} <= kernels
    spared = {"['pos_emb']", "['cond_pos_emb']", "['ln_f']['scale']", "['decoder'][0]['norm1']['bias']",
              "['decoder'][0]['self_attn']['q']['b']"}
    assert spared <= set(rest) and {rest[k] for k in set(rest) - kernels} == {0.0}
    plain = train_lib.weight_decay_tree(train_lib.TrainConfig(weight_decay=0.01), params)
    assert set(jax.tree_util.tree_leaves(plain)) == {0.01}

    decays = [float(train_lib.ema_decay(cfg, n)) for n in (0, 1, 2, 10_000, 10**7)]
    assert decays == pytest.approx([0.0, 0.0, 1 - 2 ** -0.75, 0.999, 0.9999], rel=1e-6)
    assert float(train_lib.ema_decay(train_lib.TrainConfig(ema=0.99), 0)) == pytest.approx(0.99)
    with pytest.raises(ditjax.errors.ConfigError, match="ema=1.0"):
        train_lib.TrainConfig(ema=1.0)
    with pytest.raises(ditjax.errors.ConfigError, match="ema_power=-1"):
        train_lib.TrainConfig(ema=0.9, ema_power=-1)

    # Through the train step, on a quadratic loss: EMA == params after updates 1 and 2, then the warmed decay.
    fake = types.SimpleNamespace(loss=lambda p, batch, key, train: (
        sum(jnp.sum(x ** 2) for x in jax.tree_util.tree_leaves(p)), {}))
    step_cfg = train_lib.TrainConfig(steps=10, warmup_steps=0, lr=0.1, ema=0.9999, ema_power=0.75, augment=False)
    step = jax.jit(train_lib.make_train_step(fake, step_cfg, jax.random.PRNGKey(0)))
    p0 = _toy_params()
    state = train_lib.TrainState(step=jnp.zeros((), jnp.int32), params=p0, opt_state=train_lib.flat_adamw_init(p0),
                                 ema=p0)
    for _ in range(2):
        state, _ = step(state, {})
        assert leaves_equal(state.ema, state.params)
    before = state.ema
    state, _ = step(state, {})
    d = 1 - 2 ** -0.75
    for e, b, p in zip(*(jax.tree_util.tree_leaves(t) for t in (state.ema, before, state.params))):
        np.testing.assert_allclose(np.asarray(e), d * np.asarray(b) + (1 - d) * np.asarray(p), rtol=1e-5, atol=1e-7)
    assert not leaves_equal(state.ema, state.params)


def test_ravel_and_unravel_are_inverse():
    params = _toy_params()
    flat = train_lib.ravel(params)
    assert flat.shape == (3 * 3 * 2 * 4 + 5 + 20 + 1,) and flat.dtype == jnp.float32
    assert leaves_equal(train_lib.unravel_like(params, flat), params)
    with pytest.raises(ValueError, match="the vector has 3 values"):
        train_lib.unravel_like(params, jnp.zeros(3))


# Global norm below / above the clip of 1.0; and per-leaf decay rates (only kernels decay, a higher encoder rate).
@pytest.mark.parametrize("grad_scale,groups", [(0.01, {}), (50.0, {}),
                                               (0.01, dict(decay_only_weights=True, encoder_weight_decay=0.3))])
def test_flat_adamw_matches_the_optax_chain(grad_scale, groups):
    """Clip, Adam, decoupled weight decay and the warm-up + cosine schedule on flat moments give optax's
    per-leaf numbers, through warm-up and decay."""
    cfg = train_lib.TrainConfig(steps=8, warmup_steps=3, lr=1e-2, weight_decay=0.1, grad_clip=1.0, **groups)
    opt = train_lib.make_optimizer(cfg)
    ref_p = flat_p = _toy_params()
    ref_s, flat_s = opt.init(ref_p), train_lib.flat_adamw_init(flat_p)

    @jax.jit
    def both(ref_p, ref_s, flat_p, flat_s, grads):
        updates, ref_s = opt.update(grads, ref_s, ref_p)
        flat_p, flat_s, norm = train_lib.flat_adamw_update(cfg, grads, flat_s, flat_p)
        return optax.apply_updates(ref_p, updates), ref_s, flat_p, flat_s, norm

    for i in range(6):
        grads = jax.tree_util.tree_map(lambda x: grad_scale * x, _toy_params(seed=10 + i))
        ref_p, ref_s, flat_p, flat_s, norm = both(ref_p, ref_s, flat_p, flat_s, grads)
        np.testing.assert_allclose(float(norm), float(optax.tree_utils.tree_norm(grads)), rtol=1e-6)
        for a, b in zip(jax.tree_util.tree_leaves(flat_p), jax.tree_util.tree_leaves(ref_p)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=1e-6)
    adam = ref_s[-1][0]  # chain(clip, adamw): adamw's first element is scale_by_adam's state
    np.testing.assert_allclose(np.asarray(flat_s["mu"]), np.asarray(train_lib.ravel(adam.mu)), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(np.asarray(flat_s["nu"]), np.asarray(train_lib.ravel(adam.nu)), rtol=1e-5, atol=1e-12)
    assert int(flat_s["count"]) == int(adam.count) == 6
    assert not leaves_equal(flat_p, _toy_params())  # the steps moved the params


def test_flat_optimizer_trains_and_its_checkpoint_round_trips(policy, dataset, tmp_path):
    """A fit with flat moments and EMA runs, checkpoints its flat state and resumes from it; a per-leaf
    template cannot read that state and says so."""
    cfg = tcfg(flat_optimizer=True, ema=0.9, steps=4, save_every=0)
    state = train_lib.fit(policy, dataset, cfg, tmp_path / "flat", meta={}, progress=False)
    assert set(state.opt_state) == {"count", "mu", "nu"} and int(state.opt_state["count"]) == 4
    fresh = train_lib.init_state(policy, cfg, jax.random.PRNGKey(0))
    assert not leaves_equal(state.params, fresh.params) and not leaves_equal(state.ema, state.params)
    restored, meta = train_lib.restore_state(tmp_path / "flat", fresh)
    assert meta["step"] == 4 and leaves_equal(restored.opt_state, state.opt_state)
    assert leaves_equal(restored.params, state.params) and leaves_equal(restored.ema, state.ema)
    per_leaf = train_lib.init_state(policy, tcfg(ema=0.9, flat_optimizer=False), jax.random.PRNGKey(0))
    with pytest.raises(ckpt_lib.CheckpointError, match="missing.*flat_optimizer=False"):
        train_lib.restore_state(tmp_path / "flat", per_leaf)


def test_device_data_trains_like_streamed_batches(policy, dataset, tmp_path):
    """The dataset held on the device, batches gathered inside the step: the same run as batches streamed from
    the host (same indices, augmentation keys and updates); a host hook is refused with the reason."""
    cfg = tcfg(steps=3, save_every=0, log_every=1)
    host = train_lib.fit(policy, dataset, cfg, tmp_path / "host", meta={}, progress=False)
    dev = train_lib.fit(policy, dataset, tcfg(steps=3, save_every=0, log_every=1, device_data=True),
                        tmp_path / "dev", meta={}, progress=False)
    losses = [[r["loss"] for r in map(json.loads, (tmp_path / d / "metrics.jsonl").read_text().splitlines())]
              for d in ("host", "dev")]
    assert len(losses[0]) == 3
    np.testing.assert_allclose(losses[1], losses[0], rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(dev.params), jax.tree_util.tree_leaves(host.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="batch_transform"):
        train_lib.fit(policy, dataset, tcfg(device_data=True), tmp_path / "hook", meta={}, progress=False,
                      batch_transform=lambda b: b)


def test_device_data_refuses_a_dataset_over_half_the_device_memory():
    class Device:
        device_kind = "Fake GPU"

        def memory_stats(self):
            return {"bytes_limit": 8 * 2**30}

    class Mesh:
        devices = np.array([Device()], dtype=object)

    train_lib._check_device_room(4 * 2**30, Mesh())  # exactly half fits
    with pytest.raises(ValueError, match=r"takes 4\.50 GiB, more than half of the 8\.00 GiB of Fake GPU"):
        train_lib._check_device_room(int(4.5 * 2**30), Mesh())


def test_flat_adamw_takes_one_norm_over_one_vector():
    """The point of the flat form: one concatenation and one reduction, however many leaves the params have
    (the per-leaf chain takes a reduction per leaf, twice)."""
    cfg = train_lib.TrainConfig(steps=8, warmup_steps=3)
    params = _toy_params()
    jaxpr = jax.make_jaxpr(lambda g, s, p: train_lib.flat_adamw_update(cfg, g, s, p))(
        params, train_lib.flat_adamw_init(params), params)
    prims = [e.primitive.name for e in jaxpr.jaxpr.eqns]
    assert prims.count("reduce_sum") == 1 and prims.count("concatenate") == 1
    per_leaf = jax.make_jaxpr(lambda g: optax.tree_utils.tree_norm(g))(params)
    assert [e.primitive.name for e in per_leaf.jaxpr.eqns].count("reduce_sum") == len(jax.tree_util.tree_leaves(params))


def test_init_params_start_a_fresh_run_and_its_ema_but_not_a_resume(policy, dataset, tmp_path):
    """fit's init_params hook (train.py --tokenizer-weights) sets the starting params and the EMA; the first
    update has learning rate 0 (warm-up from 0), so after one step both are still exactly the hook's params."""
    shifted = lambda p: jax.tree.map(lambda x: 0.5 * x, p)
    cfg = tcfg(steps=1, ema=0.9, save_every=0, weight_decay=0.0)
    fresh = train_lib.init_state(policy, cfg, jax.random.split(jax.random.PRNGKey(cfg.seed))[0])
    state = train_lib.fit(policy, dataset, cfg, tmp_path / "hook", meta={}, progress=False, init_params=shifted)
    assert leaves_equal(state.params, shifted(fresh.params)) and leaves_equal(state.ema, shifted(fresh.params))
    resumed = train_lib.fit(policy, dataset, tcfg(steps=1, ema=0.9, save_every=0, weight_decay=0.0),
                            tmp_path / "hook", meta={}, progress=False, resume=True,
                            init_params=lambda p: jax.tree.map(jnp.zeros_like, p))
    assert leaves_equal(resumed.params, state.params)   # restored, not re-initialised
    with pytest.raises(ValueError, match="structure"):
        train_lib.fit(policy, dataset, cfg, tmp_path / "bad", meta={}, progress=False,
                      init_params=lambda p: {"only": jnp.zeros(1)})
    assert not (tmp_path / "bad").exists()   # refused before the run folder was made


def test_cli_tokenizer_weights_hook_loads_the_file_into_every_camera(tmp_path):
    sys.path.insert(0, str(ROOT))
    import train as train_cli
    from safetensors.numpy import save_file
    from tests.test_convert import _torchvision_resnet18
    sd = _torchvision_resnet18(seed=3)
    path = tmp_path / "resnet18.safetensors"
    save_file(sd, str(path))
    early = ditjax.PolicyConfig.preset("dit_release", cameras=("camera",))
    hook, meta = train_cli._tokenizer_init(path, early, resumed={})
    assert meta["file"] == "resnet18.safetensors" and len(meta["sha256"]) == 64
    cfg = ditjax.PolicyConfig.preset("dit_release", cameras=CAMS, image_size=IMAGE, proprio_dim=4, action_dim=3,
                                     chunk=CHUNK, d_model=32, heads=2, ffn_dim=32, enc_layers=1, dec_layers=1)
    params = hook(jax.eval_shape(ditjax.make_policy(cfg).init, jax.random.PRNGKey(0)))
    for cam in CAMS:
        np.testing.assert_array_equal(params["tokenizers"][cam]["layer4"][1]["conv2"]["w"],
                                      sd["layer4.1.conv2.weight"].transpose(2, 3, 1, 0))
    assert train_cli._tokenizer_init(path, early, resumed={"steps": 5}) == (None, None)


def test_constant_schedule_and_the_baselines_recommended_training():
    const = train_lib.TrainConfig(lr=1e-5, warmup_steps=0, lr_schedule="constant", steps=100, max_minutes=1.0)
    sched = train_lib.learning_rate_schedule(const)
    assert [float(sched(s)) for s in (0, 50, 99, 10_000)] == pytest.approx([1e-5] * 4)
    warm = train_lib.learning_rate_schedule(train_lib.TrainConfig(lr=1e-5, warmup_steps=10, lr_schedule="constant"))
    assert [float(warm(s)) for s in (0, 5, 10, 10_000)] == pytest.approx([0.0, 5e-6, 1e-5, 1e-5])
    assert train_lib.budget_warning(const, 0, 1.0, 10.0) is None   # a constant rate has no schedule to cut short
    with pytest.raises(ditjax.errors.ConfigError, match="lr_schedule='linear'"):
        train_lib.TrainConfig(lr_schedule="linear")
    sys.path.insert(0, str(ROOT))
    import train as train_cli
    fields = {f.name for f in dataclasses.fields(train_lib.TrainConfig)}
    act = train_lib.TrainConfig(**train_cli.base_train_settings("act", {}, False, fields))
    assert (act.lr, act.batch_size, act.weight_decay, act.grad_clip, act.augment, act.lr_schedule) == \
        (1e-5, 8, 1e-4, 0.0, False, "constant")
    dp = train_lib.TrainConfig(**train_cli.base_train_settings("dp_transformer", {}, False, fields))
    assert (dp.lr, dp.b1, dp.b2, dp.weight_decay, dp.warmup_steps, dp.ema, dp.ema_power) == \
        (1e-4, 0.9, 0.95, 1e-3, 1000, 0.9999, 0.75)
    assert (dp.decay_only_weights, dp.encoder_weight_decay) == (True, 1e-6)
    assert train_cli.base_train_settings("dit_release", {}, False, fields) == {}        # TrainConfig's defaults
    assert train_cli.base_train_settings("act", {"lr": 2e-5, "junk": 1}, False, fields) == {"lr": 2e-5}  # a resume
    early = {name: ditjax.PolicyConfig.preset(name, cameras=("camera",)) for name in ("act", "dp_unet")}
    assert train_cli.action_norm_for(early["act"]) == "gaussian" and train_cli.action_norm_for(early["dp_unet"]) is None


def test_dataset_action_norm_gaussian(data_dir):
    from ditjax.data.normalize import unnormalize
    minmax = load_dataset(data_dir, image_size=IMAGE, chunk=CHUNK)
    gauss = load_dataset(data_dir, image_size=IMAGE, chunk=CHUNK, action_norm="gaussian")
    assert minmax.stats["actions"].mode == "minmax" and gauss.stats["actions"].mode == "gaussian"
    np.testing.assert_allclose(gauss.actions.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(gauss.actions.std(0), 1.0, rtol=1e-4)
    np.testing.assert_allclose(unnormalize(gauss.stats["actions"], gauss.actions),
                               unnormalize(minmax.stats["actions"], minmax.actions), atol=1e-5)
    np.testing.assert_array_equal(gauss.proprio, minmax.proprio)
    with pytest.raises(ValueError, match="either stats or action_norm"):
        load_dataset(data_dir, image_size=IMAGE, chunk=CHUNK, stats=minmax.stats, action_norm="gaussian")
    with pytest.raises(ValueError, match="action_norm must be one of"):
        load_dataset(data_dir, image_size=IMAGE, chunk=CHUNK, action_norm="l2")
