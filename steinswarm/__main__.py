"""`python -m steinswarm` is the `steinswarm` command."""

from steinswarm.cli import main

raise SystemExit(main())
