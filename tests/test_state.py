"""s_t's layout: `pack` and `unpack` are inverse, and the parts sit where Sec. IV-F lists them."""

import jax
import jax.numpy as jnp
import numpy as np

from arbjax import env as env_lib
from arbjax.task import state as s_t


def test_pack_then_unpack_gives_the_parts_back():
    config = env_lib.default_config()
    env = env_lib.BaxterReach(config)
    obs = env.reset(jax.random.PRNGKey(0)).obs
    g = config.num_goals
    a_h = jnp.asarray([0.3, -0.4])
    sub = jnp.arange(2 * g, dtype=jnp.float32).reshape(g, 2) / 10
    b = jnp.asarray([0.2, 0.5, 0.3])
    s = s_t.pack(a_h, sub, b, obs, config)
    assert s.shape == (s_t.size(g),) == (17,)
    p = s_t.unpack(s, g)
    np.testing.assert_array_equal(p.user_action, a_h)
    np.testing.assert_array_equal(p.sub_actions, sub)
    np.testing.assert_array_equal(p.scores, b)
    scale = 0.5 * config.workspace_size
    np.testing.assert_allclose(p.gripper, (obs.gripper_pos - jnp.asarray(config.workspace_center)) / scale, rtol=1e-6)
    np.testing.assert_allclose(p.goal_dist, obs.goal_dist / scale, rtol=1e-6)
    np.testing.assert_allclose(p.obstacle_dist[0], obs.obstacle_dist / scale, rtol=1e-6)
    np.testing.assert_array_equal(s_t.without_user(s), s[2:])


def test_unpack_keeps_leading_axes():
    s = jnp.arange(5 * 4 * 17, dtype=jnp.float32).reshape(5, 4, 17)
    p = s_t.unpack(s, 3)
    assert p.user_action.shape == (5, 4, 2) and p.sub_actions.shape == (5, 4, 3, 2)
    assert p.scores.shape == (5, 4, 3) and p.obstacle_dist.shape == (5, 4, 1)
    np.testing.assert_array_equal(jnp.concatenate([x.reshape(5, 4, -1) for x in p], -1), s)
