"""nerfgrad's benchmarks, run from the repository root as modules: ``.venv/bin/python -m bench.rest``.

- bench.engine: engine throughput against a matmul roofline, in process.
- bench.rest: REST latency and throughput, batching on/off, JSON against binary, the latency floor.
- bench.grpc_api: gRPC unary and Plan-stream round trips, batching on/off, the transport floor.
- bench.rmp: motion-policy control steps/s, in process and over REST.
- bench.wakeup: what a short sleep costs the next engine call (why the server spins).
- bench.hotspots: py-spy samples of the server under one caller.
- bench.peers: the served head against the peer baselines (needs a finished bake).
- bench.head_size: head width against accuracy, beside the dense grids (needs a finished bake).

Shared: bench.harness (timing loops, percentiles, the stamp, JSON out, the scene), bench.http1
(the raw HTTP/1.1 load client); the servers come from tools.testing, as the tests' do.
"""
