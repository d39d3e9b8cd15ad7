"""Camera frames per second of envs.render for W worlds x C cameras, as a markdown table.

    python benchmarks/render.py                       # CPU-sized: 1 and 64 worlds
    python benchmarks/render.py --full --out benchmarks/RESULTS_render.md   # 1, 64, 1024 worlds (GPU)

The scene is an envs task (ALOHA) at its reset state, one distinct reset per world; it falls back to a small
inline primitive scene when the envs package has no tasks.
"""

import argparse
import datetime
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
from mujoco import mjx  # noqa: E402

from envs import render  # noqa: E402

FALLBACK = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <light dir="0.3 0.2 -1" directional="true"/>
    <geom type="plane" size="0 0 0.1"/>
    <geom type="box" pos="0.1 0 0.1" size="0.05 0.08 0.1"/>
    <geom type="sphere" pos="-0.1 0.1 0.06" size="0.06"/>
    <body pos="0 -0.15 0.2"><freejoint/><geom type="capsule" size="0.03 0.08"/>
      <geom type="cylinder" pos="0.12 0 0" size="0.04 0.05"/></body>
    <camera name="cam_a" pos="0 0 1"/><camera name="cam_b" pos="0.8 0 0.6" xyaxes="0 1 0 -0.6 0 0.8"/>
    <camera name="cam_c" pos="0 0.8 0.6" xyaxes="-1 0 0 0 -0.6 0.8"/><camera name="cam_d" pos="0 -1 1"/>
  </worldbody>
</mujoco>
"""


def _scene(task: str):
    """(name, mj_model, cameras, reset(key) -> mjx.Data)."""
    try:
        import envs
        tasks = tuple(getattr(envs, "TASKS", ()))
    except ImportError:
        tasks = ()
    if tasks:
        task = task or tasks[0]
        env = envs.make(task, cameras=())
        cams = tuple(env.mj_model.camera(i).name for i in range(env.mj_model.ncam))[:4]
        return task, env.mj_model, cams, lambda key: env.reset(key).data
    model = mujoco.MjModel.from_xml_string(FALLBACK)
    data = mjx.make_data(mjx.put_model(model))
    mx = mjx.put_model(model)
    return "inline primitives", model, ("cam_a", "cam_b", "cam_c", "cam_d"), lambda key: mjx.forward(mx, data)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="", help="envs task (default: the first of envs.TASKS)")
    parser.add_argument("--worlds", type=int, nargs="+", default=None, help="world counts (default 1 64)")
    parser.add_argument("--full", action="store_true", help="1, 64 and 1024 worlds")
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--shadows", action="store_true")
    parser.add_argument("--geoms-per-step", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default="", help="markdown file to append the table to")
    args = parser.parse_args(argv)
    worlds = args.worlds or ([1, 64, 1024] if args.full else [1, 64])

    name, model, cams, reset = _scene(args.task)
    renderer = render.make_renderer(model, cams, args.size, args.size, shadows=args.shadows,
                                    geoms_per_step=args.geoms_per_step)
    frames_fn = jax.jit(jax.vmap(renderer))
    reset_fn = jax.jit(jax.vmap(reset))
    device = jax.devices()[0]
    card = getattr(device, "device_kind", device.platform)
    rows = []
    for n in worlds:
        data = reset_fn(jax.random.split(jax.random.key(0), n))
        t0 = time.perf_counter()
        jax.block_until_ready(frames_fn(data))
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(args.repeats):
            out = frames_fn(data)
        jax.block_until_ready(out)
        dt = (time.perf_counter() - t0) / args.repeats
        rows.append((n, len(cams), dt * 1e3, n * len(cams) / dt, compile_s))
        print(f"{n} worlds x {len(cams)} cameras: {dt * 1e3:.1f} ms, {n * len(cams) / dt:,.0f} frames/s", flush=True)

    ngeom = len(renderer._scene["vis_ids"])
    lines = [f"### envs.render: {name}, {args.size}x{args.size}, shadows={args.shadows}, {ngeom} visible geoms, "
             f"geoms_per_step={args.geoms_per_step}",
             f"{card} ({jax.default_backend()}), jax {jax.__version__}, "
             f"{datetime.datetime.now().strftime('%Y-%m-%d %H:%M')}", "",
             "| worlds | cameras | ms / batch | camera frames / s | first call (s) |",
             "|---:|---:|---:|---:|---:|"]
    lines += [f"| {n} | {c} | {ms:.2f} | {fps:,.0f} | {comp:.1f} |" for n, c, ms, fps, comp in rows]
    table = "\n".join(lines) + "\n"
    print(table)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "a") as f:
            f.write(table + "\n")


if __name__ == "__main__":
    main()
