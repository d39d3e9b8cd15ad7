"""Batched MJX simulation environments (ALOHA ports of ACT's sim tasks).

    env = envs.make("aloha_transfer_cube", cameras=("cam_high",), image_size=(128, 128))
    state = env.reset(key); state = env.step(state, action)     # one world; batch with jax.vmap
"""

from ditjax.errors import ConfigError
from envs.core import Env, EnvState
from envs.tasks import REGISTRY as _REGISTRY

TASKS = tuple(_REGISTRY)
ALL_CAMERAS = ("cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist")


def make(name: str, cameras: tuple | None = None, image_size=(128, 128)) -> Env:
    """Builds task `name` (see `envs.TASKS`); cameras=None: all the task's cameras; `cameras=()`: state only."""
    if name not in _REGISTRY:
        raise ConfigError(f"unknown task {name!r}; registered tasks: {TASKS}")
    cameras = tuple(getattr(_REGISTRY[name], "default_cameras", ALL_CAMERAS) if cameras is None else cameras)
    factory = None
    if cameras:
        try:
            from envs import render  # imported lazily: rendering is optional
        except ImportError as err:
            raise ImportError(
                f"cameras {cameras} need envs.render (make_renderer), which could not be imported "
                f"({err}); pass cameras=() for state-only observations") from err
        factory = render.make_renderer   # (mj_model, cameras, height, width) -> renderer
    return _REGISTRY[name](cameras=cameras, image_size=image_size, renderer_factory=factory)


__all__ = ["Env", "EnvState", "TASKS", "ALL_CAMERAS", "make"]
