"""Prometheus metrics, defined once for the process and shared by the batcher and both APIs.

Label values are bounded: ``scene`` is only ever a loaded scene's name (or ``"-"``),
``endpoint`` a route template, never a raw path, so a scan of unknown URLs cannot grow the
series without bound. Durations are seconds, sizes are points or requests.
"""

from __future__ import annotations

import gc
import time

from prometheus_client import Counter, Gauge, Histogram

_LATENCY_BUCKETS = (1e-4, 2.5e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
_SIZE_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 256, 1024, 4096, 16384, 65536, 131072)

REQUESTS = Counter("nerfgrad_requests_total", "Requests answered, by protocol, endpoint and status",
                   ["protocol", "endpoint", "status"])
LATENCY = Histogram("nerfgrad_request_duration_seconds", "Request latency from receipt to response",
                    ["protocol", "endpoint"], buckets=_LATENCY_BUCKETS)
BATCH_POINTS = Histogram("nerfgrad_batch_points", "Points per engine call", ["scene", "kind"],
                         buckets=_SIZE_BUCKETS)
BATCH_REQUESTS = Histogram("nerfgrad_batch_requests", "Requests merged into one engine call", ["scene", "kind"],
                           buckets=_SIZE_BUCKETS)
QUEUE_DELAY = Histogram("nerfgrad_queue_delay_seconds", "Time from admission to the start of its engine call",
                        ["scene"], buckets=_LATENCY_BUCKETS)
ENGINE_SECONDS = Histogram("nerfgrad_engine_seconds", "Duration of one engine call", ["scene", "kind"],
                           buckets=_LATENCY_BUCKETS)
PLAN_TICK = Histogram("nerfgrad_plan_tick_seconds",
                      "One gRPC Plan-stream message in the server's handler, from its arrival to its answer (the "
                      "policy step with its batched geometry query, and the guide); the transport is not in it",
                      buckets=_LATENCY_BUCKETS)
QUEUE_DEPTH = Gauge("nerfgrad_queue_requests", "Requests admitted and not yet computed", ["scene"])
REJECTED = Counter("nerfgrad_rejected_total", "Requests refused because the scene's queue was full", ["scene"])
ROLLOUTS = Gauge("nerfgrad_rollouts", "Server-side rollouts (REST /plan, gRPC Rollout) admitted to the rollout pool, "
                 "by state: running in a worker thread, or queued for one", ["state"])
ROLLOUTS_REJECTED = Counter("nerfgrad_rollouts_rejected_total",
                            "Rollouts refused because the rollout pool's workers and queue were full")
SPIN_SECONDS = Counter("nerfgrad_spin_seconds_total",
                       "Event-loop time spent busy-polling with nothing else to do (--spin-us): the CPU that "
                       "spinning costs, i.e. rounds of the spin loop in which no request was handled")
SCENE_LOADS = Counter("nerfgrad_scene_loads_total",
                      "Scenes (re)loaded from the scenes directory while serving, by result: loaded (a new scene), "
                      "swapped (a new version), unloaded (gone from the directory), failed (the old version, if any, "
                      "stays served)", ["result"])
SCENES_FAILING = Gauge("nerfgrad_scenes_failing",
                       "Scenes whose files on disk failed to load at the last try (GET /scenes/{scene} says why)")
GC_PAUSE = Histogram("nerfgrad_gc_pause_seconds",
                     "Python garbage-collector pauses, by generation: every thread of the process waits them out, "
                     "so each one is latency some request pays", ["generation"], buckets=_LATENCY_BUCKETS)

_gc_started: list[float] = []


def _on_gc(phase: str, info: dict) -> None:
    if phase == "start":
        _gc_started.append(time.perf_counter())
    elif _gc_started:
        GC_PAUSE.labels(str(info["generation"])).observe(time.perf_counter() - _gc_started.pop())


def watch_gc() -> None:
    """Time every garbage collection into GC_PAUSE (idempotent)."""
    if _on_gc not in gc.callbacks:
        gc.callbacks.append(_on_gc)
