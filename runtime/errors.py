"""Errors of the inference core.

`GraphError` is a `ValueError`: every problem with a graph, its potentials or the options of `infer` is a value
the caller passed, and the message says what was expected and what arrived.
"""

from steinswarm.errors import SteinswarmError


class GraphError(SteinswarmError, ValueError):
    """A factor graph, a potential's output, or an inference option is not what the core expects."""
