"""Functional environment API (brax / mujoco_playground style) with per-world NaN isolation.

An `Env` is written for ONE world: `reset(key) -> EnvState`, `step(state, action) -> EnvState`,
both pure and jit-able; batch them with `jax.vmap`. The static `mjx.Model` lives on the env object.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ditjax.errors import ConfigError


def _import_mjx():
    """`mujoco.mjx`, without the two lines it prints on import when the optional Warp backend is absent.

    mujoco-mjx 4.x prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." from
    `mujoco/mjx/warp/__init__.py` on every import (we use the JAX backend only). Any other line it prints is
    passed on to stdout.
    """
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx as module
    for line in buf.getvalue().splitlines():
        if not line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:")):
            print(line)
    return module


mjx = _import_mjx()


def refresh_poses(model, data):
    """Body, geom, site and camera poses recomputed from `data.qpos`. `mjx.step` computes them before it
    integrates, so after a step they describe the start of its last substep (5 ms behind qpos); this makes
    images, end-effector positions and object poses match the proprioception, as in dm_control (ACT's
    simulator). Contacts stay those found at the last substep. Physics is unchanged: every step recomputes
    them from qpos."""
    return mjx.camlight(model, mjx.kinematics(model, data))


@dataclasses.dataclass(frozen=True)
class EnvState:
    """State of one world. `obs = {"images": {cam: uint8[H,W,3]}, "proprio": f32[P]}`."""

    data: Any            # mjx.Data
    obs: dict
    reward: jax.Array    # f32[]
    done: jax.Array      # bool[]
    success: jax.Array   # f32[] in [0, 1], latched: 1 once the success rule held at some step
    metrics: dict        # str -> f32[], includes "progress"
    info: dict           # "step" int32[], "diverged" bool[], "instruction" int32[]

    def replace(self, **kw) -> "EnvState":
        return dataclasses.replace(self, **kw)


jax.tree_util.register_dataclass(
    EnvState, data_fields=["data", "obs", "reward", "done", "success", "metrics", "info"], meta_fields=[])

ASSETS = os.path.join(os.path.dirname(__file__), "assets")


def load_model(task_xml: str, edit=None) -> mujoco.MjModel:
    """Loads `envs/assets/<task_xml>` (which includes its robot's MJCF) as an MjModel. `edit(spec)`, if given,
    changes the `mujoco.MjSpec` before it is compiled (a task variant's extra contact pairs)."""
    path = os.path.join(ASSETS, task_xml)
    if not os.path.exists(path):
        raise FileNotFoundError(f"MJCF {path!r} not found; expected one of {sorted(os.listdir(ASSETS))}")
    if edit is None:
        return mujoco.MjModel.from_xml_path(path)
    spec = mujoco.MjSpec.from_file(path)
    edit(spec)
    return spec.compile()


def contact_arrays(data):
    """(geom ids int32[ncon, 2], signed distance f32[ncon]) of an mjx.Data, across MJX versions."""
    impl = getattr(data, "_impl", None)
    contact = getattr(impl, "contact", None) if impl is not None else None
    if contact is None:
        contact = data.contact
    return contact.geom, contact.dist


def _sanitize(x):
    """Replaces non-finite floats by 0 so a frozen, diverged world carries no NaN/inf."""
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
        return jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
    return x


def _all_finite(data) -> jax.Array:
    return jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))


class Env:
    """Base class: physics stepping, episode bookkeeping and divergence handling.

    Subclasses define `_reset_data(key, data) -> (data, instruction_index)`, `_ctrl(action)`,
    `_proprio(data)` and `_evaluate(data) -> (reward, success_now, progress_now)`.
    """

    name: str = ""
    robot: str = ""
    instructions: tuple = ()
    action_dim: int = 0
    proprio_dim: int = 0
    horizon: int = 0
    control_dt: float = 0.0
    stages: tuple = ()  # names of reward levels 1, 2, ... (metrics["stage"] is the highest one reached)

    def __init__(self, mj_model: mujoco.MjModel, *, cameras: tuple = (), image_size=(128, 128),
                 renderer_factory: Callable | None = None):
        self.mj_model = mj_model
        self.mjx_model = mjx.put_model(mj_model)
        self.cameras = tuple(cameras)
        self.image_size = tuple(int(s) for s in image_size)
        n_sub = self.control_dt / mj_model.opt.timestep
        if abs(n_sub - round(n_sub)) > 1e-6:
            raise ValueError(f"control_dt {self.control_dt} is not a multiple of the MJCF timestep "
                             f"{mj_model.opt.timestep}")
        self.n_substeps = int(round(n_sub))
        self.fps = 1.0 / self.control_dt
        known = self.camera_names
        for cam in self.cameras:
            if cam not in known:
                raise ConfigError(f"unknown camera {cam!r} for {self.name}; available: {known}")
        self._renderer = None
        if self.cameras:
            if renderer_factory is None:
                raise ValueError("cameras were requested but no renderer factory was given")
            h, w = self.image_size
            self._renderer = renderer_factory(mj_model, self.cameras, h, w)

    @property
    def camera_names(self) -> list[str]:
        """Every camera the task's model defines (those an env or a checkpoint may ask for)."""
        return [self.mj_model.camera(i).name for i in range(self.mj_model.ncam)]

    # ------------------------------------------------------------------ helpers for tasks

    def geom_id(self, name: str) -> int:
        return self.mj_model.geom(name).id

    def qpos_adr(self, joint_name: str) -> int:
        """Start of a joint's entries in qpos (e.g. a free joint's position then quaternion)."""
        return int(self.mj_model.jnt_qposadr[self.mj_model.joint(joint_name).id])

    def touching(self, data, geoms_a, geoms_b) -> jax.Array:
        """True when any geom of `geoms_a` is in contact (penetration < 0) with any of `geoms_b`."""
        geom, dist = contact_arrays(data)
        a = jnp.isin(geom[:, 0], jnp.array(geoms_a)) & jnp.isin(geom[:, 1], jnp.array(geoms_b))
        b = jnp.isin(geom[:, 1], jnp.array(geoms_a)) & jnp.isin(geom[:, 0], jnp.array(geoms_b))
        return jnp.any((a | b) & (dist < 0))

    # ------------------------------------------------------------------ subclass hooks
    def _reset_data(self, key, data):
        raise NotImplementedError

    def _ctrl(self, action):
        raise NotImplementedError

    def _proprio(self, data):
        raise NotImplementedError

    def _evaluate(self, data):
        raise NotImplementedError

    # ------------------------------------------------------------------ API
    def render_images(self, data) -> dict:
        """{camera: uint8[H, W, 3]} of one world's data ({} when the env has no cameras)."""
        if self._renderer is None:
            return {}
        rgb = self._renderer(data).rgb
        return {cam: rgb[i] for i, cam in enumerate(self.cameras)}

    def _obs(self, data, images=None) -> dict:
        images = self.render_images(data) if images is None else images
        return {"images": images, "proprio": jnp.nan_to_num(self._proprio(data)).astype(jnp.float32)}

    def observe(self, state: EnvState) -> EnvState:
        """`state` with its images re-rendered from its physics (after steps taken with `render=False`)."""
        return state.replace(obs=dict(state.obs, images=self.render_images(state.data)))

    def reset(self, key) -> EnvState:
        """Randomised initial state of one world."""
        data = mjx.make_data(self.mjx_model)
        data, instruction = self._reset_data(key, data)
        # Positions only (bodies, geoms, sites, cameras): all that observations and experts read
        # at reset; the first step's mjx.step runs the full forward pass. A full mjx.forward here
        # would double the compile time of every reset.
        data = refresh_poses(self.mjx_model, data)
        return EnvState(
            data=data, obs=self._obs(data), reward=jnp.float32(0.0),
            done=jnp.array(False), success=jnp.float32(0.0),
            metrics={"progress": jnp.float32(0.0), "stage": jnp.float32(0.0)},
            info={"step": jnp.int32(0), "diverged": jnp.array(False),
                  "instruction": jnp.asarray(instruction, jnp.int32)},
        )

    def step(self, state: EnvState, action, render: bool = True) -> EnvState:
        """Applies a `action_dim` action for one control step (`n_substeps` physics steps).

        render=False skips the cameras: the new state keeps the old images (stale) until `observe` is
        called. Closed-loop rollouts that query the policy every k steps render only when it looks.

        A world whose qpos/qvel become non-finite, or that is given a non-finite action (a diverged policy: some
        tasks' action maps would hide it, e.g. Franka's clip), ends its episode as a failure: done=True,
        success=0, info["diverged"]=True, and its data is frozen at the last (sanitised) state.
        """
        action = jnp.asarray(action, jnp.float32)
        old = state.data
        data = old.replace(ctrl=self._ctrl(action))
        data = jax.lax.fori_loop(0, self.n_substeps, lambda _, d: mjx.step(self.mjx_model, d), data)
        data = refresh_poses(self.mjx_model, data)
        diverged = state.info["diverged"] | ~_all_finite(data) | ~jnp.all(jnp.isfinite(action))
        frozen = jax.tree_util.tree_map(_sanitize, old)
        data = jax.tree_util.tree_map(lambda new, keep: jnp.where(diverged, keep, new), data, frozen)
        reward, success_now, progress = self._evaluate(data)
        step = state.info["step"] + 1
        ok = ~diverged
        success = jnp.where(ok, jnp.maximum(state.success, success_now.astype(jnp.float32)), 0.0)
        progress = jnp.where(ok, jnp.maximum(state.metrics["progress"], progress), 0.0)
        stage = jnp.where(ok, jnp.maximum(state.metrics["stage"], reward), 0.0)
        info = dict(state.info, step=step, diverged=diverged)
        return EnvState(
            data=data, obs=self._obs(data, None if render else state.obs["images"]),
            reward=jnp.where(ok, reward, 0.0).astype(jnp.float32),
            done=(step >= self.horizon) | diverged, success=success.astype(jnp.float32),
            metrics=dict(state.metrics, progress=progress.astype(jnp.float32), stage=stage.astype(jnp.float32)),
            info=info,
        )
