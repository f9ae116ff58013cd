#!/usr/bin/env bash
# Smoke test of the built images (`make docker-smoke`): run the service container as a user would,
# wait for its HEALTHCHECK (/readyz), query REST and a gRPC Plan stream, then stop it with SIGTERM
# and require a clean exit.
#
# Why a script and not a pytest: it needs a Docker daemon and the built images, which the test
# suite must not need. It only uses the host's python3 standard library and `docker`.
#
# Usage: scripts/docker-smoke.sh [IMAGE] [PLANNER_IMAGE]
# Env:   DOCKER (default docker), SCENE (default lego), READY_TIMEOUT_S (default 180),
#        STOP_TIMEOUT_S (default 30: docker stop's grace period before SIGKILL),
#        SCENES_DIR (a host folder mounted read-only over the image's scenes, e.g. one written by
#        `nerfgrad demo-scene`; default: the scenes baked into the image),
#        SMOKE_GRPC (default 1; 0 skips the gRPC checks, and says so, for a server without gRPC).
set -euo pipefail

IMAGE="${1:-nerfgrad:latest}"
PLANNER_IMAGE="${2:-nerfgrad-planner:latest}"
DOCKER="${DOCKER:-docker}"
SCENE="${SCENE:-lego}"
READY_TIMEOUT_S="${READY_TIMEOUT_S:-180}"
STOP_TIMEOUT_S="${STOP_TIMEOUT_S:-30}"
SCENES_DIR="${SCENES_DIR:-}"
SMOKE_GRPC="${SMOKE_GRPC:-1}"
NAME="nerfgrad-smoke-$$"

say() { printf '[docker-smoke] %s\n' "$*"; }
fail() { say "FAIL: $*"; "$DOCKER" logs --tail 60 "$NAME" 2>&1 | sed 's/^/[service] /' || true; exit 1; }
cleanup() { "$DOCKER" rm -f "$NAME" >/dev/null 2>&1 || true; }
trap cleanup EXIT

# Ports published on loopback only, host side chosen by Docker, so the smoke test never collides
# with a `make serve` or another smoke run. The HEALTHCHECK interval is shortened for the test.
mount=()
if [ -n "$SCENES_DIR" ]; then mount=(-v "$(cd "$SCENES_DIR" && pwd):/opt/nerfgrad/scenes:ro"); fi
say "starting $IMAGE as $NAME${SCENES_DIR:+ with scenes from $SCENES_DIR}"
"$DOCKER" run -d --name "$NAME" \
    -p 127.0.0.1::8000 -p 127.0.0.1::50051 \
    -e NERFGRAD_THREADS=1 "${mount[@]}" \
    --health-interval 2s --health-start-period 120s \
    "$IMAGE" >/dev/null

http_port="$("$DOCKER" port "$NAME" 8000/tcp | head -n 1 | sed 's/.*://')"
grpc_port="$("$DOCKER" port "$NAME" 50051/tcp | head -n 1 | sed 's/.*://')"
base="http://127.0.0.1:${http_port}"
say "REST on $base, gRPC on 127.0.0.1:${grpc_port}"

# 1. Health: the image's own HEALTHCHECK (GET /readyz from inside) must turn "healthy".
deadline=$((SECONDS + READY_TIMEOUT_S))
while :; do
    state="$("$DOCKER" inspect -f '{{.State.Status}} {{.State.Health.Status}}' "$NAME")"
    case "$state" in
        "running healthy") break ;;
        running*) ;;
        *) fail "container is '$state' before becoming healthy" ;;
    esac
    [ "$SECONDS" -lt "$deadline" ] || fail "not healthy after ${READY_TIMEOUT_S}s (state: $state)"
    sleep 1
done
say "HEALTHCHECK: healthy after ${SECONDS}s"

# 2. REST: /healthz and /readyz from outside, then POST /scenes/$SCENE/gradient with a known point set.
python3 - "$base" "$SCENE" <<'EOF' || fail "REST checks"
import json, math, sys, urllib.request

base, scene = sys.argv[1], sys.argv[2]
for path in ("/healthz", "/readyz"):
    with urllib.request.urlopen(base + path, timeout=10) as r:
        assert r.status == 200, (path, r.status)
        print(f"[docker-smoke] GET {path}: {r.status}")

points = [[0.0, 0.0, 0.0], [1.2, 0.0, 0.3], [0.0, -1.1, 0.8]]
req = urllib.request.Request(
    f"{base}/scenes/{scene}/gradient",
    data=json.dumps({"points": points}).encode(),
    headers={"Content-Type": "application/json"},
    method="POST",
)
with urllib.request.urlopen(req, timeout=30) as r:
    assert r.status == 200, r.status
    body = json.load(r)
d, g = body["distance"], body["gradient"]
assert len(d) == len(points) and len(g) == len(points), body
assert all(math.isfinite(x) for x in d), d
assert all(len(v) == 3 and all(math.isfinite(c) for c in v) for v in g), g
print(f"[docker-smoke] POST /scenes/{scene}/gradient: distance={[round(x, 4) for x in d]}")

# The problem+json path through the container too: an unknown scene is a 404.
try:
    urllib.request.urlopen(urllib.request.Request(
        f"{base}/scenes/no-such-scene/gradient", data=b'{"points": [[0, 0, 0]]}',
        headers={"Content-Type": "application/json"}, method="POST"), timeout=10)
    raise AssertionError("unknown scene answered 2xx")
except urllib.error.HTTPError as e:
    assert e.code == 404 and e.headers.get_content_type() == "application/problem+json", (e.code, e.headers)
    print("[docker-smoke] unknown scene: 404 application/problem+json")
EOF

# 3. gRPC: the standard health service (what the Kubernetes grpc probe calls), from the service
# image, then a Plan stream from the planner image (the nerfgrad-client's committed stubs; no torch).
if [ "$SMOKE_GRPC" = "0" ]; then
    say "SKIPPED: gRPC health and Plan stream (SMOKE_GRPC=0)"
else
"$DOCKER" exec "$NAME" python -c "
import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
with grpc.insecure_channel('127.0.0.1:' + __import__('os').environ['NERFGRAD_GRPC_PORT']) as ch:
    s = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=''), timeout=10).status
assert s == health_pb2.HealthCheckResponse.SERVING, s
print('[docker-smoke] gRPC health: SERVING')
" || fail "gRPC health check"

"$DOCKER" run --rm --network "container:$NAME" -e SCENE="$SCENE" "$PLANNER_IMAGE" python -c "
import math, os, queue
import grpc
from nerfgrad_client._proto import geometry_pb2 as pb, geometry_pb2_grpc as rpc

scene, n, dt = os.environ['SCENE'], 50, 0.01
answers = queue.Queue()

def ticks():
    # A point robot, integrated at 100 Hz with the acceleration streamed back for each tick.
    p, v = [1.4, 0.0, 0.6], [0.0, 0.0, 0.0]
    for i in range(n):
        msg = dict(position=pb.Vec3(x=p[0], y=p[1], z=p[2]), velocity=pb.Vec3(x=v[0], y=v[1], z=v[2]))
        if i == 0:
            msg.update(scene=scene, goal=pb.Vec3(x=-1.4, y=0.0, z=0.6))
        yield pb.PlanRequest(**msg)
        a = answers.get(timeout=30).acceleration
        v = [v[0] + dt * a.x, v[1] + dt * a.y, v[2] + dt * a.z]
        p = [p[k] + dt * v[k] for k in range(3)]

seqs = []
with grpc.insecure_channel('127.0.0.1:50051') as ch:
    for resp in rpc.GeometryStub(ch).Plan(ticks(), timeout=60):
        assert math.isfinite(resp.distance), resp
        seqs.append(resp.seq)
        answers.put(resp)
assert seqs == list(range(n)), seqs
print(f'[docker-smoke] gRPC Plan stream: {n} ticks answered in order, last distance {resp.distance:.4f}')
" || fail "gRPC Plan stream"
fi

# 4. Graceful stop: docker stop sends SIGTERM; the server must drain and exit 0 within the grace
# period (137 would mean Docker had to SIGKILL it).
say "docker stop (SIGTERM, ${STOP_TIMEOUT_S}s grace)"
"$DOCKER" stop -t "$STOP_TIMEOUT_S" "$NAME" >/dev/null
code="$("$DOCKER" inspect -f '{{.State.ExitCode}}' "$NAME")"
[ "$code" = "0" ] || fail "exit code $code after SIGTERM (expected 0)"
say "stopped cleanly (exit 0)"
say "OK: $IMAGE"
