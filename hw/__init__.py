"""MBot hardware over LCM: MBot-compatible message types, an asyncio LCM adapter, the robot interface.

Needs no torch and knows nothing of the agent.
"""
