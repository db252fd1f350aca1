"""steinswarm: decentralized multi-robot planning with Stein Variational Belief Propagation.

This package only holds the version, the root of the error classes (`steinswarm.errors`) and the command-line
entry point; the work lives in the top-level packages `runtime` (numerical core), `agent`, `bridge`, `hw`,
`sim_hw` and `experiments`.
"""

__version__ = "0.1.0"
PROTOCOL_VERSION = 1
