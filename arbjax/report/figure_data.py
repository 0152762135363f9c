"""What the trajectory figure draws beyond the evaluation's trace, computed by compiled programs
(pure JAX) so that the figure itself is numpy and matplotlib alone.

For one episode (the figure's: one user, one method, the first episode of the first seed) the
evaluation program returns its start (scene, true goal) and its per-step sub-policy actions and
goal scores; one small program of this module makes of them, at every step s_t, the arbitration's
mixture: the FVMM of the sub-policy actions and goal scores the agent saw (`vonmises`), its
density over `ANGLES`, each component's weighted density and the goal scores.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arbjax import compilation, vonmises

ANGLES = np.linspace(-np.pi, np.pi, 256)  # directions (rad) of the insets' polar plots


def mixtures(sub_actions: jax.Array, scores: jax.Array, config: vonmises.VonMisesConfig) -> dict[str, jax.Array]:
    """The FVMM at each step of one episode, for the insets; pure.

    Args:
      sub_actions: (T, G, 2) normalised sub-policy actions a^R_{t,g}.
      scores: (T, G) goal scores b_t.
      config: the run's decision-point test.

    Returns:
      `density` (T, A) over `ANGLES`, `components` (T, G, A) each w_g f(. | mu_g, kappa_g) and
      `scores` (T, G); the verdict at each step is the trace's `multimodal`.
    """
    angles = jnp.asarray(ANGLES, jnp.float32)

    def at(sub, b):
        mix = vonmises.from_subpolicies(sub, b, config)
        density = jnp.exp(jax.vmap(lambda a: vonmises.mixture_log_prob(a, *mix))(angles))
        components = mix.weights[:, None] * jnp.exp(
            jax.vmap(lambda loc, kappa: vonmises.log_prob(angles, loc, kappa))(mix.locs, mix.concentrations))
        return {"density": density, "components": components, "scores": b}

    return jax.vmap(at)(sub_actions, scores)


def episode_figure(extras: dict[str, Any], config: vonmises.VonMisesConfig) -> dict[str, Any]:
    """The figure's data of one episode from its rollout's extras (`evaluate.make_rollout`), the
    mixtures as a small program of their own (not in the evaluation program it would enlarge)."""
    return {"scene": extras["scene"], "true_goal": extras["true_goal"],
            **_mixtures(extras["sub_actions"], extras["scores"], config)}


_mixtures = compilation.jit(mixtures, static_argnums=2)
