"""The live swarm dashboard (`steinswarm view`, `steinswarm swarm --view`): a view server that is itself a bridge
server for browser pages and holds one bridge client per robot, and the page it serves (plain HTML/CSS/JS in
`static/`). `core` is the pure part (per-robot state, rate limits), `server` the asyncio shell, `replay` plays a
finished run, `cli` the command. See docs/view.md."""
