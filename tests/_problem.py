"""The RFC 9457 problem-body check the REST tests share."""

from __future__ import annotations

import httpx

PROBLEM = "application/problem+json"


def problem(r: httpx.Response, status: int, *fragments: str) -> dict:
    """Assert ``r`` is a problem+json answer with this status whose detail holds ``fragments``."""
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert body["status"] == status and body["type"] == "about:blank" and body["title"] and body["code"]
    for f in fragments:
        assert f in body["detail"], body["detail"]
    return body
