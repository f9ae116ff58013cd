"""Typed errors, the same on both transports.

A planner handles "my request was wrong" (InvalidArgumentError, NotFoundError, TooLargeError)
differently from "the service is busy or unreachable" (OverloadedError, TransportError,
DeadlineExceededError), so each case has its own class, whichever transport raised it. HTTP
statuses and gRPC codes map onto them one to one:

=========================  ==================  ==================  ===========
error                      HTTP                gRPC                retried
=========================  ==================  ==================  ===========
InvalidArgumentError       400, 406, 415, 422  INVALID_ARGUMENT    no
NotFoundError              404                 NOT_FOUND           no
TooLargeError              413                 RESOURCE_EXHAUSTED  no
OverloadedError            503                 UNAVAILABLE         yes
TransportError             (no reply)          UNAVAILABLE, ...    yes
DeadlineExceededError      (timeout)           DEADLINE_EXCEEDED   no
ServerError                other 5xx           INTERNAL, ...       no
=========================  ==================  ==================  ===========
"""

from __future__ import annotations

from typing import Any, Mapping


class NerfgradError(Exception):
    """Base of every error the client raises.

    ``status`` is the HTTP status (int) or the gRPC code name (str), ``problem`` the server's
    RFC 9457 problem document where there was one, else ``{}``. ``field`` names the request
    field the server refused, where it named one (REST: the problem's ``field``; gRPC: the
    ``field`` trailer), else None.
    """

    def __init__(self, message: str, *, status: int | str | None = None,
                 problem: Mapping[str, Any] | None = None, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.status = status
        self.problem = dict(problem or {})
        self.field = field if field is not None else self.problem.get("field")


class InvalidArgumentError(NerfgradError, ValueError):
    """The request was malformed: a wrong shape, NaN/inf, a radius out of the trained range, a bad
    motion-policy parameter. Retrying the same request cannot succeed."""


class NotFoundError(NerfgradError, LookupError):
    """The scene does not exist on this server."""


class TooLargeError(NerfgradError, ValueError):
    """More points (or bytes) than the server accepts in one request; split the batch."""


class OverloadedError(NerfgradError):
    """The server's queue for the scene is full (HTTP 503 / gRPC UNAVAILABLE from the server).

    ``retry_after`` is the server's hint in seconds, or None. Retried automatically with backoff.
    """

    def __init__(self, message: str, *, retry_after: float | None = None, **kw: Any) -> None:
        super().__init__(message, **kw)
        self.retry_after = retry_after


class TransportError(NerfgradError, ConnectionError):
    """No answer from the server: connection refused or reset, DNS, TLS, a broken stream.

    A Plan stream that the server ends because it shuts down is one (status UNAVAILABLE): open a
    new stream, to another replica, and go on. So is a state written to a stream that had just
    ended, which gRPC itself would report as INTERNAL."""


class DeadlineExceededError(NerfgradError, TimeoutError):
    """The call's timeout passed before the answer came (the server abandons the work)."""


class ServerError(NerfgradError):
    """The server failed on a valid request (HTTP 500 / gRPC INTERNAL and the like)."""


def http_error(status: int, problem: Mapping[str, Any] | None, text: str = "",
               retry_after: float | None = None) -> NerfgradError:
    """The error for an HTTP status, with the problem document's detail as the message."""
    problem = dict(problem or {})
    detail = problem.get("detail") or problem.get("title") or text or f"HTTP {status}"
    message = f"HTTP {status}: {detail}"
    if status in (400, 406, 415, 422):
        return InvalidArgumentError(message, status=status, problem=problem)
    if status == 404:
        return NotFoundError(message, status=status, problem=problem)
    if status == 413:
        return TooLargeError(message, status=status, problem=problem)
    if status == 503:
        return OverloadedError(message, status=status, problem=problem, retry_after=retry_after)
    if status in (502, 504):
        return TransportError(message, status=status, problem=problem)
    return ServerError(message, status=status, problem=problem)
