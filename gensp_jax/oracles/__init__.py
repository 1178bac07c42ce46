"""Exact oracles (LQR) and the lesson's classical baselines."""

from gensp_jax.oracles import lqr
from gensp_jax.oracles.baselines import is_linear, linear_baselines, oracle_returns

__all__ = ["lqr", "is_linear", "linear_baselines", "oracle_returns"]
