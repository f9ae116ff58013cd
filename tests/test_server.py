"""End to end: the real `nerfgrad serve` process (uvicorn on a free port, gRPC beside it), queried
over real HTTP, stopped by SIGTERM; and the CLI's command registry."""

from __future__ import annotations

import re
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import SCENE

from nerfgrad import cli
from nerfgrad.engine import Engine
from tools.testing import serve_process


@pytest.mark.e2e
def test_serve_end_to_end_and_graceful_sigterm(scenes_dir: Path, engine: Engine) -> None:
    # the scenes dir comes from the environment; the default log level, whose start-up lines are checked
    with serve_process(None, ["--threads", "1"], log_level=None, env={"NERFGRAD_SCENES": str(scenes_dir)},
                       capture=True) as srv, httpx.Client(base_url=srv.http_url, timeout=30) as c:
        assert [s["name"] for s in c.get("/scenes").json()] == [SCENE]
        x = np.random.default_rng(0).uniform(-1.7, 1.7, size=(64, 3)).astype(np.float32)
        d, g = engine.gradient(x)
        r = c.post(f"/scenes/{SCENE}/gradient", json={"points": x.tolist()})
        assert np.array_equal(np.array(r.json()["distance"], np.float32), d.numpy())
        assert np.array_equal(np.array(r.json()["gradient"], np.float32), g.numpy())
        r = c.post(f"/scenes/{SCENE}/gradient", content=x.astype("<f4").tobytes(),
                   headers={"content-type": "application/octet-stream", "accept": "application/octet-stream",
                            "x-shape": "64,3"})
        out = np.frombuffer(r.content, "<f4").reshape(64, 4)
        assert np.array_equal(out[:, 0], d.numpy()) and np.array_equal(out[:, 1:], g.numpy())
        r = c.post("/scenes/nowhere/esdf", json={"points": x.tolist()})
        assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
        assert "nerfgrad_batch_points" in c.get("/metrics").text
        assert srv.stop() == 0, srv.output()  # SIGTERM
        log = srv.output()
    assert "received SIGTERM: shutting down" in log and "stopped" in log
    frozen = re.search(r"froze (\d+) objects", log)  # start-up's heap is out of the collector's reach
    assert frozen and int(frozen.group(1)) > 10_000, log


def test_cli_lists_every_command_and_each_resolves(capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["--help"]) == 0
    usage = capsys.readouterr().out
    for words, (target, _) in cli.COMMANDS.items():
        assert words in usage
        assert callable(cli._resolve(target)), target  # a registered command that cannot import fails here


@pytest.mark.parametrize("words", sorted(cli.COMMANDS))
def test_every_command_prints_its_help(words: str, capsys: pytest.CaptureFixture) -> None:
    """A help string argparse cannot expand (a bare '%' in it) crashes only when a user asks
    for help, which no other test does."""
    with pytest.raises(SystemExit) as e:
        cli.main([*words.split(), "--help"])
    assert e.value.code == 0 and f"usage: nerfgrad {words}" in capsys.readouterr().out


def test_cli_dispatch(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as e:
        cli.main(["nerf", "train", "--help"])
    assert e.value.code == 0 and "usage: nerfgrad nerf train" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        cli.main(["serve", "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "--grpc-port" in out and "--max-wait-us" in out and "NERFGRAD_" in out
    assert cli.main(["teleport"]) == 2 and "unknown command 'teleport'" in capsys.readouterr().err
    assert cli.main(["nerf"]) == 2


@pytest.mark.parametrize("argv, env, says", [
    (["--spin-us", "-5"], {}, "spin_us must be an integer >= 0, got -5 (from --spin-us; variable NERFGRAD_SPIN_US)"),
    ([], {"NERFGRAD_QUEUE_SIZE": "0"},
     "queue_size must be an integer >= 1, got 0 (from NERFGRAD_QUEUE_SIZE='0'; flag --queue-size)"),
    (["--max-points", "0"], {},
     "max_points must be an integer >= 1, got 0 (from --max-points; variable NERFGRAD_MAX_POINTS)"),
    (["--threads", "0"], {}, "threads must be an integer >= 1, got 0 (from --threads; variable NERFGRAD_THREADS)"),
])
def test_serve_refuses_bad_settings_as_usage_errors(argv: list[str], env: dict, says: str,
                                                    capsys: pytest.CaptureFixture,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """A bad flag or NERFGRAD_* value stops `nerfgrad serve` before anything loads, with exit 2 and
    a message naming the setting, not a traceback."""
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(SystemExit) as e:
        cli.main(["serve", *argv])
    assert e.value.code == 2 and says in capsys.readouterr().err


def test_freeze_heap_takes_start_up_out_of_full_collections() -> None:
    """server.freeze_heap: what is alive at start-up is never walked again, so a full collection
    costs what was made since (see its docstring: 72-136 ms per full collection otherwise)."""
    import gc
    import weakref

    from nerfgrad.server import freeze_heap

    class Node:
        pass

    def cycle() -> weakref.ref:
        a, b = Node(), Node()
        a.other, b.other = b, a  # unreachable once this returns, freed only by the collector
        return weakref.ref(a)

    before = cycle()
    try:
        frozen = freeze_heap()
        # the count it returns is the collector's, less any frozen object another thread of the
        # process has freed since by refcounting (CI once saw 641,060 then 641,058)
        assert frozen > 10_000 and frozen - 1_000 < gc.get_freeze_count() <= frozen
        assert before() is None  # garbage is collected first, never frozen
        after = cycle()
        assert after() is not None
        gc.collect()
        assert after() is None  # later garbage: collected as usual
        # ...and a collection leaves the frozen heap frozen (the count may fall a little, as above)
        assert frozen - 1_000 < gc.get_freeze_count() <= frozen
    finally:
        gc.unfreeze()
    assert gc.get_freeze_count() == 0


def test_gc_pauses_are_observed_for_metrics() -> None:
    import gc

    from nerfgrad.serving import metrics

    metrics.watch_gc()
    metrics.watch_gc()  # idempotent: one callback
    assert gc.callbacks.count(metrics._on_gc) == 1
    h = metrics.GC_PAUSE.labels("2")
    before = h._sum.get()
    count = sum(b.get() for b in h._buckets)
    gc.collect()
    assert sum(b.get() for b in h._buckets) == count + 1 and h._sum.get() > before
