"""The OpenAPI document against the server that publishes it: schemathesis over every operation,
with all its checks, positive and negative data, a fixed seed and a few examples per operation
(``CONTRACT_EXAMPLES``, 25 by default: a few hundred requests), against a live server on
loopback (the real uvicorn and connection layer, not only the ASGI app).

It asserts no server error (5xx), no response off its schema (status, content type, headers,
body) and no disagreement on what is valid: a request the document admits is accepted (2xx, or a
404 for a scene name that is not loaded), one it does not admit is refused (4xx).

A few rules JSON Schema cannot state, each of which the document says in words; for positive
cases only, :func:`keep_the_rules_schema_cannot_state` makes the generated request obey them
before it is sent (the negative cases go as generated):

- a binary body (``application/octet-stream``) is whole float32 rows of finite in-range
  coordinates, and its ``X-Shape`` header gives its shape: the document can say neither that the
  header goes with that media type only nor what the bytes must hold;
- ``radii`` has one value per point (two arrays' lengths cannot be compared);
- a box query's ``lo`` is at most its ``hi`` on every axis, and its node count is within the
  server's limit for its method (--max-box-nodes with the table, --max-points with the head);
- a JSON body may take the ``radius`` and ``method`` query parameters in place of its own
  fields, but where it gives both they must agree (and a radius never goes beside per-point
  radii); a binary occupancy query gives its radius either as ``radius`` or as a fourth column.

(It also shortens positive /plan rollouts to :data:`MAX_STEPS`, for time.) And a schema-valid motion
request whose policy cannot be computed (:data:`UNCOMPUTABLE`) may be refused with 422.

Run it longer (the issue's target is 100 per operation): ``CONTRACT_EXAMPLES=100 pytest
tests/test_contract.py``.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import pytest

import schemathesis  # the test extra (pip install -e '.[test]'): a missing one fails, never skips
from conftest import SCENE

from nerfgrad.serving.batching import BatchConfig
from tools.testing import LiveServer
from nerfgrad.validation import Limits

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

EXAMPLES = int(os.environ.get("CONTRACT_EXAMPLES", "25"))
SEED = 17
BINARY = "application/octet-stream"
#: The contract server's limits (small, so that a 413 is within the generated requests' reach).
MAX_POINTS, MAX_BOX_NODES = 64, 262_144  # the box: the example 64 x 64 x 32 fits
#: Positive /plan rollouts run at most this many steps (the contract admits 100,000, seconds each):
#: the test's time, not a rule of the server.
MAX_STEPS = 20

CONFIG = schemathesis.Config.from_dict({
    "seed": SEED,
    "parameters": {"scene": SCENE},  # the loaded scene; other names are 404s, which the checks allow
    "generation": {"mode": "all", "max-examples": EXAMPLES, "database": "none", "deterministic": True},
    "checks": {"enabled": True,
               # a refusal of too large a request (413) or of a content type (415) is a refusal too
               "negative_data_rejection": {"expected-statuses": [400, 404, 405, 406, 413, 415, 422]}},
    "phases": {"stateful": {"enabled": False}},
    "request-timeout": 30,
})


@schemathesis.hook
def map_case(context: Any, case: Any) -> Any:
    """Applied to every generated case: :func:`keep_the_rules_schema_cannot_state`."""
    return keep_the_rules_schema_cannot_state(case)


#: What the motion routes answer (422) to a schema-valid request whose policy cannot be computed:
#: a rollout that diverges, an answer that would not be finite. Which parameters do that depends
#: on the dynamics, so no schema can exclude them; the description of /rmp and /plan says so.
UNCOMPUTABLE = ("the rollout diverged", "Answer not finite")


@schemathesis.hook
def filter_failure(context: Any, failure: Any, case: Any, response: Any) -> bool:
    """Keep every failure but a positive motion case refused as :data:`UNCOMPUTABLE`."""
    try:
        problem = response.json() if response.status_code == 422 else {}
    except ValueError:
        problem = {}
    uncomputable = any(m in f"{problem.get('title')} {problem.get('detail')}" for m in UNCOMPUTABLE)
    return not (uncomputable and case.operation.path in ("/scenes/{scene}/rmp", "/scenes/{scene}/plan"))


def keep_the_rules_schema_cannot_state(case: Any) -> Any:
    meta = case.meta
    # explicit examples (no generation metadata) are positive cases too
    positive = meta is None or meta.generation.mode.is_positive
    if not positive or not case.operation.path.startswith("/scenes/{scene}/"):
        return case
    occupancy = case.operation.path.endswith("occupancy")
    if isinstance(case.body, dict) and isinstance(case.body.get("obstacles"), list):
        for item in case.body["obstacles"]:
            box = item.get("box") if isinstance(item, dict) else None
            q = box.get("rotation") if isinstance(box, dict) else None
            # a rotation is a unit quaternion, normalised by the server within a range of lengths:
            # JSON Schema cannot state a vector's length
            if isinstance(q, list) and len(q) == 4 and not 1e-3 <= float(np.linalg.norm(q)) <= 1e3:
                box["rotation"] = [1.0, 0.0, 0.0, 0.0]
    if case.media_type == BINARY:
        rng = np.random.default_rng(len(case.headers or {}) + len(case.query or {}))
        n = int(rng.integers(1, 8))
        columns = 3 if not occupancy or "radius" in (case.query or {}) else 4
        rows = rng.uniform(-2.0, 2.0, size=(n, columns)).astype("<f4")
        if columns == 4:
            rows[:, 3] = 0.05
        case.body = rows.tobytes()
        case.headers = {**(case.headers or {}), "X-Shape": f"{n},{columns}"}
    elif case.operation.path.endswith("/esdf/box"):
        body = case.body
        if isinstance(body, dict) and isinstance(body.get("lo"), list) and isinstance(body.get("hi"), list):
            pairs = [sorted(v) for v in zip(body["lo"], body["hi"])]
            body["lo"], body["hi"] = [p[0] for p in pairs], [p[1] for p in pairs]
        if isinstance(body, dict) and isinstance(body.get("shape"), list) and len(body["shape"]) == 3:
            cap = MAX_BOX_NODES if body.get("method") in (None, "", "table") else MAX_POINTS
            shape = [max(1, int(n)) for n in body["shape"]]
            while shape[0] * shape[1] * shape[2] > cap:
                i = shape.index(max(shape))
                shape[i] = max(1, shape[i] // 2)
            body["shape"] = shape
    elif case.operation.path.endswith("/plan"):
        if isinstance(case.body, dict) and (case.body.get("max_steps") or 2000) > MAX_STEPS:
            case.body["max_steps"] = MAX_STEPS
    else:
        body = case.body
        own = body if isinstance(body, dict) else {}
        query = dict(case.query or {})
        if "method" in query and own.get("method") is not None:
            query["method"] = own["method"]  # given in both: the two agree
        if "radius" in query and own.get("radii"):
            del query["radius"]  # never one radius beside per-point radii
        elif "radius" in query and own.get("radius") is not None:
            query["radius"] = own["radius"]
        case.query = query
        if occupancy and isinstance(body, dict) and isinstance(body.get("radii"), list) and body["radii"]:
            n = len(body["points"])
            body["radii"] = (body["radii"] * n)[:n]
    return case


def run_contract(base_url: str) -> tuple[list[str], dict[int, int], int]:
    """Run every phase of schemathesis against ``base_url``; (each failure as text, the count of
    answers per status, the count of requests)."""
    from schemathesis.engine import Status, events, from_schema

    schema = schemathesis.openapi.from_url(f"{base_url}/openapi.json", config=CONFIG)
    failures: list[str] = []
    statuses: dict[int, int] = {}
    requests = 0
    for event in from_schema(schema).execute():
        if isinstance(event, events.ScenarioFinished):
            for interaction in event.recorder.interactions.values():
                requests += 1
                if interaction.response is not None:
                    code = interaction.response.status_code
                    statuses[code] = statuses.get(code, 0) + 1
            for case_id, checks in event.recorder.checks.items():
                for check in checks:
                    if check.status == Status.FAILURE and check.failure_info is not None:
                        f = check.failure_info
                        failures.append(f"{event.recorder.label}: {check.name}: {f.failure.title}\n"
                                        f"{f.failure.message}\n{f.code_sample}")
        elif isinstance(event, (events.NonFatalError, events.FatalError)):
            failures.append(f"error: {getattr(event, 'value', None) or getattr(event, 'exception', None)!r}")
    return failures, statuses, requests


def test_the_server_keeps_its_openapi_contract(scenes_dir, tmp_path) -> None:
    # the scene with a distance table (a coarse one: a second to make), so that method "table" and
    # the box query's default are served; small point and node limits, so that "too many" (413)
    # is within the generated arrays' reach
    import shutil

    from nerfgrad.commands.table import main_table

    shutil.copytree(scenes_dir / SCENE, tmp_path / SCENE)
    assert main_table([SCENE, "--scenes", str(tmp_path), "--resolution", "16", "--points", "2000"]) == 0
    limits = Limits(max_points=MAX_POINTS, max_box_nodes=MAX_BOX_NODES)
    with LiveServer(tmp_path, BatchConfig(threads=1, spin_us=0), limits=limits) as srv:
        failures, statuses, requests = run_contract(srv.http_url)
        assert srv.service.ready
    print(f"schemathesis: {requests} requests, answers by status {dict(sorted(statuses.items()))}")
    assert requests >= 10 * EXAMPLES  # every operation ran
    assert not [c for c in statuses if c >= 500], statuses
    unique = sorted(set(failures))
    assert not unique, f"{len(unique)} contract failures:\n\n" + "\n\n".join(unique[:20])
