"""The event loop ``nerfgrad serve`` runs on (:func:`loop_factory`).

Apart from nerfgrad.server (which imports torch and the data plane) so that bench.echo's floor
servers run on the same loop without importing those.
"""

from __future__ import annotations


def loop_factory():
    """uvloop where it is installed (a faster event loop for many small requests), else asyncio's
    (None: asyncio.Runner's default)."""
    try:
        import uvloop
    except ImportError:
        return None
    return uvloop.new_event_loop
