"""Retry with exponential backoff and full jitter, for the errors worth retrying.

Only OverloadedError (HTTP 503 / gRPC UNAVAILABLE from a full queue) and TransportError (no
answer: a replica restarting, a connection reset) are retried: every nerfgrad query is a pure
function of its inputs, so a repeat is always safe. The server's Retry-After hint, where given,
is a floor on the wait.
"""

from __future__ import annotations

import asyncio
import random
import time
from dataclasses import dataclass, field
from typing import Awaitable, Callable, TypeVar

from .errors import OverloadedError, TransportError

T = TypeVar("T")
RETRYABLE = (OverloadedError, TransportError)


@dataclass
class RetryPolicy:
    """``retries`` extra attempts; the k-th waits U(0, min(max_backoff, backoff * 2**k)) seconds.

    ``retried`` counts the attempts repeated so far (every call of this policy, and the plan
    streams reopened): what a load test behind a balancer reports beside the calls that failed."""

    retries: int = 3
    backoff: float = 0.05     # s
    max_backoff: float = 2.0  # s
    retried: int = field(default=0, compare=False)

    def delay(self, attempt: int, error: Exception) -> float:
        """How long to wait before repeat ``attempt`` + 1 (counted in ``retried``)."""
        self.retried += 1
        cap = min(self.max_backoff, self.backoff * (2 ** attempt))
        wait = random.uniform(0.0, cap)
        hint = getattr(error, "retry_after", None)
        return max(wait, min(float(hint), self.max_backoff)) if hint else wait

    def call(self, fn: Callable[[], T]) -> T:
        for attempt in range(self.retries + 1):
            try:
                return fn()
            except RETRYABLE as e:
                if attempt == self.retries:
                    raise
                time.sleep(self.delay(attempt, e))
        raise AssertionError("unreachable")

    async def acall(self, fn: Callable[[], Awaitable[T]]) -> T:
        for attempt in range(self.retries + 1):
            try:
                return await fn()
            except RETRYABLE as e:
                if attempt == self.retries:
                    raise
                await asyncio.sleep(self.delay(attempt, e))
        raise AssertionError("unreachable")
