"""Every error the bridge raises, under one root: `BridgeError` (itself a `steinswarm.errors.SteinswarmError`).

    BridgeError
      ProtocolError    the peer sent something invalid; the text goes back to it in a `status` frame
      UsageError       the local program misused the bridge API (wrong argument, duplicate name, ...)
      ServiceError     raised by a service handler for an expected failure: the caller gets `result: false`
      ConnectionLost   client: the connection is down, or went down while a request waited
      RequestTimeout   client: no reply within the request's timeout
      RequestRefused   client: the server answered with a `status` error
      ServiceFailed    client: the service ran and answered `result: false` (`.values` holds what it sent)

The split between the first two follows h11: "you sent something wrong" versus "you called me wrong". The old
homes (`bridge.protocol`, `bridge.server`, `bridge.client`) re-export these names.
"""

from __future__ import annotations

from typing import Any

from steinswarm.errors import SteinswarmError


class BridgeError(SteinswarmError):
    """Base of every error the bridge raises."""


class ProtocolError(BridgeError):
    """The peer sent something invalid; `str(err)` is the hint sent back, `request_id` the offending id."""

    def __init__(self, msg: str, request_id: int | str | None = None) -> None:
        super().__init__(msg)
        self.request_id = request_id


class UsageError(BridgeError):
    """The local program misused the bridge API (wrong argument, duplicate name, not connected, ...)."""


class ServiceError(BridgeError):
    """Raised by a service handler for an expected failure: the caller gets `result: false`."""


class ConnectionLost(BridgeError):
    """The connection is down (or went down while a request waited for its reply)."""


class RequestTimeout(BridgeError):
    """No reply arrived within the request's timeout."""


class RequestRefused(BridgeError):
    """The server answered with a `status` error (bad request, unknown name, not authenticated)."""


class ServiceFailed(BridgeError):
    """The service ran and reported `result: false`; `values` holds what it sent back."""

    def __init__(self, msg: str, values: Any = None) -> None:
        super().__init__(msg)
        self.values = values
