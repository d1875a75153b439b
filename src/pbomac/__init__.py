"""pbomac: PAC-Bayesian offline meta-reinforcement learning (Sun et al., Applied Intelligence 2023)."""

from pbomac import envs  # noqa: F401  (registers the benchmarks with Gymnasium)

__version__ = "0.1.0"
