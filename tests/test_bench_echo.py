"""bench.echo's pure-gRPC floors are served without torch: a floor's server process imports only
what its floor needs, so that bench.grpc_transport's floor servers (one process each) start in
well under a second instead of the ~5 s that importing torch and the data plane takes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from bench.echo import FLOORS
from tools.testing import HOST, free_port

ROOT = Path(__file__).resolve().parents[1]

#: In a fresh interpreter: serve each floor named in argv[1] (name -> address) as
#: ``python -m bench.echo`` does (serve_echo, here in a thread each), echo one message on each,
#: then say what was echoed and whether torch or nerfgrad's servicer was ever imported.
SCRIPT = """
import json, os, sys, threading
import grpc
from bench.echo import ECHO, serve_echo

addresses = json.loads(sys.argv[1])
for name, address in addresses.items():
    threading.Thread(target=serve_echo, args=(name, address), daemon=True).start()
echoed = {}
for name, address in addresses.items():
    with grpc.insecure_channel(address) as ch:
        grpc.channel_ready_future(ch).result(timeout=30)
        echoed[name] = [m.decode() for m in ch.stream_stream(ECHO)(iter([b"ping"]), timeout=30)]
print(json.dumps({"echoed": echoed, "loaded": sorted(m for m in ("torch", "nerfgrad.api.grpc") if m in sys.modules)}),
      flush=True)
os._exit(0)  # the servers' threads never return
"""


def test_the_pure_grpc_floors_serve_without_importing_torch() -> None:
    pure = [f.name for f in FLOORS if f.server not in ("plan-zero-work", "plan-busy")]
    assert len(pure) == len(FLOORS) - 2
    addresses = {name: f"{HOST}:{free_port()}" for name in pure}
    out = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(addresses)], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["echoed"] == {name: ["ping"] for name in pure}
    assert report["loaded"] == [], f"a pure-gRPC floor's server imported {report['loaded']}"
