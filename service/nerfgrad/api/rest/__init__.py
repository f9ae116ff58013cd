"""The REST adapter (FastAPI): decode JSON or raw float32, call the data plane, encode the answer.

Nothing here decides what a valid request is: :class:`~nerfgrad.serving.dataplane.GeometryService` runs
:mod:`nerfgrad.validation` for REST and gRPC alike. This module owns only what is HTTP's: content
negotiation, the body size limit (413 before anything is parsed), problem+json rendering
(api/errors.py), health, readiness and Prometheus metrics.

Binary format (``application/octet-stream``), for large batches: the body is a row-major array
of little-endian IEEE-754 float32 and the ``X-Shape: N,C`` header states its shape.

- Requests: C = 3 (x, y, z) for every query; occupancy also takes C = 4 (x, y, z, radius) for
  per-point radii, else the ``radius`` query parameter. ``method`` is a query parameter.
- Responses, when the request's ``Accept`` header prefers ``application/octet-stream`` to JSON: the
  same encoding, with ``X-Shape`` and ``X-Fields`` (column names) headers. occupancy: ``N`` /
  ``probability``; esdf: ``N`` / ``distance``; gradient: ``N,4`` / ``distance,gx,gy,gz``.

Content negotiation (:func:`_negotiate`) follows RFC 9110 §12.5.1: media ranges with q-values,
``application/*`` and ``*/*``; q=0 means "not acceptable". No Accept header, or one that ranks
both equally (``*/*``), gets JSON; one that admits neither gets 406 before any work is done.
"""

from nerfgrad.api.rest.app import create_app
from nerfgrad.api.rest.codec import BINARY, FIELDS_HEADER, SHAPE_HEADER, VERSION_HEADER

__all__ = ["BINARY", "FIELDS_HEADER", "SHAPE_HEADER", "VERSION_HEADER", "create_app"]
