"""ditjax: the DiT-Block Policy (Dasari et al. 2024) as pure-JAX functions.

    import ditjax
    cfg = ditjax.PolicyConfig.preset("dit_release", cameras=("cam_high", "cam_low", "cam_right_wrist"))
    policy = ditjax.make_policy(cfg)   # Policy(cfg, init, loss, sample)

The names below are loaded on first use (PEP 562), so importing a light submodule such as `ditjax.errors` or
`ditjax.xla_cpu` does not import JAX.
"""

import importlib

_FROM_POLICY = ("Policy", "PolicyConfig", "count_params", "make_policy")
_MODULES = ("diffusion", "dit", "dit_decoder", "nn", "policy", "vision")
__all__ = [*_FROM_POLICY, *_MODULES]


def __getattr__(name):
    if name in _FROM_POLICY:
        return getattr(importlib.import_module("ditjax.policy"), name)
    if name in _MODULES:
        return importlib.import_module(f"ditjax.{name}")
    raise AttributeError(f"module 'ditjax' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *__all__])
