"""The per-robot asyncio agent (SVBP-MPC over the bridge, driving an MBot through `hw`) and the loopback swarm.

The only package that composes `runtime`, `bridge` and `hw`; only the loopback launcher also composes `sim_hw`.
"""
