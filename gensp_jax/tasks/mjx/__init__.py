"""Physics task families on MuJoCo MJX (one file a family; MJCF files under `assets/`).

- `pendulum`: swing-up / balance; mass, length, damping vary.
- `cartpole`: pole length and mass, cart mass vary.
- `reacher`: 2- or 3-link planar arm; link lengths and masses vary, a target per task.
- `reacher_multi`: 2- and 3-link arms in one family (several embodiments, common padded spaces).
- `brax_adapter.brax_family`: any brax `Env` plus a parameter-override function -> a family
  (`hopper`: torso mass and friction; `inverted_pendulum`: pole mass).
"""

from gensp_jax.tasks.mjx.base import MJXEnv, PhysState
from gensp_jax.tasks.mjx.cartpole import CartPoleEnv, CartPoleParams, cartpole
from gensp_jax.tasks.mjx.pendulum import PendulumEnv, PendulumParams, pendulum
from gensp_jax.tasks.mjx.reacher import ReacherEnv, ReacherParams, reacher, reacher_multi

__all__ = ["MJXEnv", "PhysState", "CartPoleEnv", "CartPoleParams", "cartpole", "PendulumEnv",
           "PendulumParams", "pendulum", "ReacherEnv", "ReacherParams", "reacher", "reacher_multi"]
