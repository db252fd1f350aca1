"""A scoped work-around for a defect of `runtime.messages.coefficients` with `weighting="uniform"`.

The uniform (paper) coefficients c^j = log phi_t(x_t^j) + sum_{u != s} log m_{u->t}(x_t^j) - log m_{s->t}(x_t^j)
- log N are not normalized, so on a graph with loops every message is (about) the sum of up to deg-1 others and
|log m| grows geometrically: on an 8-robot instance it reaches ~1e7 after 20 iterations and ~1e29 after 100 (float32
and float64 alike), where float32 has no digits left for the softmax weights, and it ends in NaN on some instances
("log belief of node ... is NaN"). Messages are defined up to a constant per message, so subtracting
logsumexp_j c^j changes neither the normalized belief weights nor any gradient of log m in exact arithmetic; it only
keeps the numbers finite. `runtime/` is owned elsewhere, so this patches the module attribute the SVBP and PBP
steps call, for the duration of a `with` block only, and restores it after.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from runtime import messages as _msg


def _normalized(original):
    def coefficients(cg, log_phi, log_msgs, weighting):
        c = original(cg, log_phi, log_msgs, weighting)
        if weighting == "uniform" and c.numel():
            # softmax over sender particles: a per-message constant, so nothing but the scale changes
            c = torch.log_softmax(c, dim=-1)
        return c

    coefficients.__wrapped__ = original
    return coefficients


@contextlib.contextmanager
def normalized_uniform_messages() -> Iterator[None]:
    """Within the block, uniform-weighted message coefficients are normalized per message (see module doc)."""
    original = _msg.coefficients
    _msg.coefficients = _normalized(original)
    try:
        yield
    finally:
        _msg.coefficients = original
