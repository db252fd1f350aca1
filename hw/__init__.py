"""MBot hardware over LCM: MBot-compatible message types, an asyncio LCM adapter, the robot interface, deadman.

Needs no torch and knows nothing of the agent.
"""
