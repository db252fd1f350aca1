"""The rosbridge-style websocket API over msgpack: protocol core, asyncio server and client, command line.

Needs no torch and knows nothing of the agent, so a laptop can query robots with a plain install.
"""
