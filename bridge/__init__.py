"""The rosbridge v2 websocket API: msgpack on binary frames, rosbridge JSON on text frames, one port and one op
table; a pure protocol core (codec, op table, per-connection sessions), an asyncio server and client around it,
and a command line.

Needs no torch and knows nothing of the agent, so a laptop can query robots with a plain install.
"""
