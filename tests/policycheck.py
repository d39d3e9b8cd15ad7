"""The training step the policy tests share: one AdamW update that also returns d loss / d actions.

tests/test_policy.py (the DiT policy) and tests/test_baselines.py (ACT, the Diffusion Policies) compile it once
per policy; the action gradient shows which action steps the loss reads (padded steps must get zero).
"""

import jax
import optax


def adamw_step_with_action_grads(policy, opt):
    """jit(step)(params, opt_state, batch, key) -> (params, opt_state, loss, metrics, d loss / d actions)."""

    @jax.jit
    def step(params, opt_state, batch, key):
        def loss_of(p, actions):
            return policy.loss(p, {**batch, "actions": actions}, key)

        (loss, metrics), (g_params, g_actions) = jax.value_and_grad(loss_of, argnums=(0, 1), has_aux=True)(
            params, batch["actions"])
        updates, opt_state = opt.update(g_params, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, metrics, g_actions

    return step
