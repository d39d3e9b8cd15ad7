"""ditjax: the DiT-Block Policy (Dasari et al. 2024) as pure-JAX functions.

    import ditjax
    cfg = ditjax.PolicyConfig.preset("dit_release", cameras=("cam_high", "cam_low", "cam_right_wrist"))
    policy = ditjax.make_policy(cfg)   # Policy(cfg, init, loss, sample)
"""

from ditjax import diffusion, dit, dit_decoder, nn, policy, vision
from ditjax.policy import Policy, PolicyConfig, count_params, make_policy

__all__ = ["Policy", "PolicyConfig", "count_params", "make_policy",
           "diffusion", "dit", "dit_decoder", "nn", "policy", "vision"]
