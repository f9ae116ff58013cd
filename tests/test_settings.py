"""nerfgrad.settings: the flags and NERFGRAD_* variables generated from the config dataclasses.

The serve table must reach every field of every config dataclass, keep every flag and variable
that deployments use, read booleans from the environment in the usual spellings, let a flag beat
its variable, and turn a bad value into exit 2 naming both the flag and the variable.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from nerfgrad import cli
from nerfgrad.api.grpc import GrpcConfig, GrpcServer, side_server
from nerfgrad.api.http import HttpConfig
from nerfgrad.serving.batching import BatchConfig
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.serving.motion import MotionConfig
from nerfgrad.server import ServeConfig
from nerfgrad.settings import ConfigError, Table, check, group, leaf_fields, setting
from nerfgrad.validation import Limits

ROOT = Path(__file__).resolve().parents[1]
CONFIGURATION = ROOT / "docs" / "configuration.md"
BEGIN, END = "<!-- flags:begin -->", "<!-- flags:end -->"
MiB = 1 << 20


def _serve(argv: list[str], environ: dict[str, str] | None = None) -> ServeConfig:
    table = Table.of(ServeConfig)
    ap = argparse.ArgumentParser(prog="nerfgrad serve")
    table.add_to(ap)
    cfg, _ = table.parse_args(ap, argv, environ or {})
    return cfg


def _usage_error(argv: list[str], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
                 env: dict[str, str] | None = None) -> str:
    """`nerfgrad serve ARGV` with ENV: must exit 2 before anything loads; returns stderr."""
    for k, v in (env or {}).items():
        monkeypatch.setenv(k, v)
    with pytest.raises(SystemExit) as e:
        cli.main(["serve", *argv])
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    return err


# --- coverage ----------------------------------------------------------------------------------

def test_the_serve_table_reaches_every_field_of_every_config_dataclass() -> None:
    table = Table.of(ServeConfig)
    assert {ServeConfig, *table.groups.values()} == {ServeConfig, BatchConfig, Limits, GrpcConfig, MotionConfig,
                                                      HttpConfig}
    for cls in table.groups.values():  # each group's dataclass lists all its fields, none missed by the walk
        assert {f.name for f in dataclasses.fields(cls)} == {p[-1] for p in leaf_fields(ServeConfig)
                                                             if table.groups.get(p[:-1]) is cls}
    for path in leaf_fields(ServeConfig):
        option = table.option(path)  # raises KeyError for a field neither an option nor bound to one
        assert option.meta["help"] and option.flag.startswith("--"), path
        assert option.env and option.env.startswith("NERFGRAD_"), path
    options = {o.path for o in table.options}
    assert {("batch", "inline_idle_us"), ("batch", "max_batch_requests"), ("shutdown_grace_s",),
            ("grpc", "max_message_bytes"), ("grpc", "max_concurrent_streams"), ("motion", "rollout_workers"),
            ("motion", "rollout_queue")} <= options
    # GrpcConfig's listening address and drain grace are ServeConfig's, not flags of their own
    assert table.option("grpc.port").path == ("grpc_port",)
    assert table.option("grpc.drain_grace_s").path == ("shutdown_grace_s",)


def test_every_flag_and_variable_deployments_used_keeps_its_name_and_default() -> None:
    table = Table.of(ServeConfig)
    before = {"--host": "127.0.0.1", "--http-port": 8000, "--grpc-port": 50051, "--threads": 1,
              "--max-batch-points": 65536, "--max-wait-us": 200, "--queue-size": 1024, "--inline-max-points": 64,
              "--spin-us": 2000, "--max-points": 100_000, "--max-body-bytes": 16 * MiB, "--access-log": False,
              "--log-level": "info"}
    by_flag = {o.flag: o for o in table.options}
    for flag, default in before.items():
        o = by_flag[flag]
        assert o.default == default and o.env == "NERFGRAD_" + flag[2:].upper().replace("-", "_"), flag
    assert by_flag["--scenes"].env == "NERFGRAD_SCENES" and "NERFGRAD_NO_BATCHING" in by_flag["--batching"].envs
    assert _serve([]) == ServeConfig()  # nothing given: exactly the dataclasses' defaults


def test_the_newly_reachable_settings_reach_the_servers() -> None:
    cfg = _serve(["--inline-idle-us", "5", "--max-batch-requests", "3", "--retry-after-s", "4",
                  "--motion-rollout-workers", "2", "--motion-rollout-queue", "0",
                  "--shutdown-grace-s", "2.5", "--grpc-max-message-bytes", "4096",
                  "--grpc-max-concurrent-streams", "8", "--grpc-port", "0", "--host", "127.0.0.2"])
    assert (cfg.batch.inline_idle_us, cfg.batch.max_batch_requests, cfg.batch.retry_after_s) == (5, 3, 4)
    assert cfg.shutdown_grace_s == 2.5 and cfg.motion == MotionConfig(rollout_workers=2, rollout_queue=0)

    async def servers() -> tuple[object, object]:
        service = GeometryService([])
        return side_server(service, cfg), side_server(service, _serve(["--grpc-port", "off"]))

    on, off = asyncio.run(servers())
    assert isinstance(on, GrpcServer)
    assert on.config == GrpcConfig(host="127.0.0.2", port=0, max_message_bytes=4096, max_concurrent_streams=8,
                                   drain_grace_s=2.5)
    assert not isinstance(off, GrpcServer) and _serve([], {"NERFGRAD_GRPC_PORT": "OFF"}).grpc_port is None
    assert _serve(["--no-batching"]).batching is False and _serve(["--threads", "none"]).batch.threads is None


# --- sources: flags, variables, booleans -------------------------------------------------------

@pytest.mark.parametrize("word, value", [("1", True), ("true", True), ("YES", True), ("On", True),
                                         ("0", False), ("False", False), ("no", False), ("OFF", False)])
def test_booleans_from_the_environment(word: str, value: bool) -> None:
    assert _serve([], {"NERFGRAD_ACCESS_LOG": word}).access_log is value
    assert _serve([], {"NERFGRAD_NO_BATCHING": word}).batching is (not value)  # the variable of --no-batching
    assert _serve([], {"NERFGRAD_BATCHING": word}).batching is value


def test_an_empty_variable_is_unset() -> None:
    assert _serve([], {"NERFGRAD_MAX_WAIT_US": "", "NERFGRAD_ACCESS_LOG": ""}) == ServeConfig()


def test_a_flag_beats_its_variable() -> None:
    env = {"NERFGRAD_MAX_WAIT_US": "5", "NERFGRAD_NO_BATCHING": "1", "NERFGRAD_ACCESS_LOG": "yes",
           "NERFGRAD_GRPC_PORT": "off"}
    cfg = _serve(["--max-wait-us", "7", "--batching", "--no-access-log", "--grpc-port", "50052"], env)
    assert (cfg.batch.max_wait_us, cfg.batching, cfg.access_log, cfg.grpc_port) == (7, True, False, 50052)
    cfg = _serve([], env)
    assert (cfg.batch.max_wait_us, cfg.batching, cfg.access_log, cfg.grpc_port) == (5, False, True, None)


@pytest.mark.parametrize("argv, env, says", [
    (["--max-wait-us", "-1"], {},
     ["max_wait_us must be an integer >= 0, got -1", "from --max-wait-us", "NERFGRAD_MAX_WAIT_US"]),
    ([], {"NERFGRAD_MAX_WAIT_US": "-1"},
     ["max_wait_us must be an integer >= 0, got -1", "from NERFGRAD_MAX_WAIT_US='-1'", "flag --max-wait-us"]),
    (["--max-wait-us", "soon"], {}, ["--max-wait-us: 'soon' is not an integer", "NERFGRAD_MAX_WAIT_US"]),
    ([], {"NERFGRAD_SHUTDOWN_GRACE_S": "x"},
     ["NERFGRAD_SHUTDOWN_GRACE_S: 'x' is not a number", "flag --shutdown-grace-s"]),
    ([], {"NERFGRAD_SHUTDOWN_GRACE_S": "nan"},
     ["shutdown_grace_s must be a number >= 0, got nan", "NERFGRAD_SHUTDOWN_GRACE_S", "--shutdown-grace-s"]),
    ([], {"NERFGRAD_ACCESS_LOG": "maybe"}, ["NERFGRAD_ACCESS_LOG: 'maybe' is not a boolean", "flag --access-log"]),
    ([], {"NERFGRAD_BATCHING": "1", "NERFGRAD_NO_BATCHING": "1"}, ["NERFGRAD_BATCHING and NERFGRAD_NO_BATCHING"]),
    (["--grpc-port", "65536"], {},
     ["grpc_port must be an integer between 0 and 65535", "--grpc-port", "NERFGRAD_GRPC_PORT"]),
    (["--grpc-max-concurrent-streams", "0"], {},
     ["max_concurrent_streams must be an integer >= 1", "--grpc-max-concurrent-streams",
      "NERFGRAD_GRPC_MAX_CONCURRENT_STREAMS"]),
    (["--motion-rollout-workers", "0"], {},
     ["rollout_workers must be an integer >= 1", "--motion-rollout-workers", "NERFGRAD_MOTION_ROLLOUT_WORKERS"]),
    ([], {"NERFGRAD_LOG_LEVEL": "loud"}, ["log_level must be one of", "NERFGRAD_LOG_LEVEL", "--log-level"]),
    (["--max-body-bytes", "0"], {},
     ["max_body_bytes must be an integer >= 1", "--max-body-bytes", "NERFGRAD_MAX_BODY_BYTES"]),
])
def test_a_bad_value_is_a_usage_error_naming_the_flag_and_the_variable(
        argv: list[str], env: dict[str, str], says: list[str], capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    err = _usage_error(argv, capsys, monkeypatch, env)
    for s in says:
        assert s in err, err
    assert "Traceback" not in err


def test_config_errors_name_their_field() -> None:
    """The field is carried by the exception, not guessed from its message."""
    for make, name in [(lambda: BatchConfig(spin_us=-1), "spin_us"), (lambda: BatchConfig(threads=0), "threads"),
                       (lambda: Limits(max_points=0), "max_points"), (lambda: GrpcConfig(port=-1), "port"),
                       (lambda: MotionConfig(rollout_queue=-1), "rollout_queue"),
                       (lambda: ServeConfig(shutdown_grace_s=-1.0), "shutdown_grace_s")]:
        with pytest.raises(ConfigError) as e:
            make()
        assert e.value.field == name and isinstance(e.value, ValueError)


# --- adding a dataclass, and mistakes the table refuses ----------------------------------------

@dataclass(frozen=True)
class Pool:
    size: int = setting(4, min=1, help="workers")
    note: str | None = setting(None, help="a note")

    def __post_init__(self) -> None:
        check(self)


@dataclass(frozen=True)
class Root:
    verbose: bool = setting(False, help="talk more")
    pool: Pool = group(Pool, title="pool", prefix="pool-")  # the one line that adds a dataclass


def test_a_new_config_dataclass_is_one_line_in_its_root() -> None:
    table = Table.of(Root, env_prefix="TEST_")
    assert [(o.flag, o.env) for o in table.options] == [
        ("--verbose", "TEST_VERBOSE"), ("--pool-size", "TEST_POOL_SIZE"), ("--pool-note", "TEST_POOL_NOTE")]
    ap = argparse.ArgumentParser()
    table.add_to(ap)
    cfg, _ = table.parse_args(ap, ["--pool-size", "9"], {"TEST_POOL_NOTE": "hi", "TEST_VERBOSE": "on"})
    assert cfg == Root(verbose=True, pool=Pool(size=9, note="hi"))
    with pytest.raises(SystemExit):
        table.parse_args(ap, ["--pool-size", "0"], {})


def test_the_table_refuses_fields_it_cannot_make_flags_of() -> None:
    @dataclass
    class Bare:
        x: int = 1  # no help text

    @dataclass
    class Tuple:
        x: tuple[int, int] = setting((1, 2), help="a pair")

    @dataclass
    class Clash:
        max_x: int = setting(1, help="one")
        other: int = setting(2, help="two", flag="max-x")

    for cls, says in [(Bare, "neither a setting"), (Tuple, "settings are int, float"), (Clash, "--max-x")]:
        with pytest.raises(TypeError, match=says):
            Table.of(cls)


@dataclass
class Command:
    """A pipeline command's root: a positional name, a switch, a choice list and a JSON value."""

    name: str = setting(help="scene name", positional=True)
    goal: str | None = setting(None, positional=True, metavar="GOAL", help="an optional second word")
    quick: bool = setting(False, switch=True, help="smoke sizes")
    no_report: bool = setting(False, switch=True, help="write no report")
    guide: str = setting("grid", choices=("grid", "none"), help="the guide")
    params: dict | None = setting(None, help="overrides, a JSON object")

    def __post_init__(self) -> None:
        check(self)


def _command(argv: list[str]) -> Command:
    table = Table.of(Command, env_prefix=None)
    ap = argparse.ArgumentParser(prog="cmd")
    table.add_to(ap)
    return table.parse_args(ap, argv, {})[0]


def test_a_positional_a_switch_a_choice_and_a_json_object() -> None:
    assert _command(["lego"]) == Command(name="lego")
    assert _command(["lego", "far", "--quick", "--no-report", "--guide", "none", "--params", '{"obstacle_r": 0.25}']) \
        == Command("lego", "far", True, True, "none", {"obstacle_r": 0.25})
    table = Table.of(Command, env_prefix=None)
    assert [(o.flag, o.envs) for o in table.options][:4] == [("name", ()), ("GOAL", ()), ("--quick", ()),
                                                              ("--no-report", ())]
    ap = argparse.ArgumentParser(prog="cmd")
    table.add_to(ap)
    usage = ap.format_usage()
    assert "cmd [-h] [--quick] [--no-report]" in usage and "name [GOAL]" in usage, usage
    assert "--no-quick" not in ap.format_help()  # a switch has one flag


@pytest.mark.parametrize("argv, says", [
    ([], "the following arguments are required: name"),
    (["lego", "--guide", "far"], "guide must be one of grid, none, got 'far' (from --guide)"),
    (["lego", "--params", "{obstacle_r"], "--params is not JSON"),
    (["lego", "--params", "[1, 2]"], "--params: '[1, 2]' is not a JSON object"),
    (["lego", "--quick=yes"], "ignored explicit argument"),
])
def test_a_pipeline_commands_bad_value_is_one_line_and_exit_2(argv: list[str], says: str,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        _command(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and says in err, err
    lines = err.strip().splitlines()  # the usage, then the one line saying what is wrong
    assert lines[-1].startswith("cmd: error: ") and not any("error" in x for x in lines[:-1]), err


def test_a_switch_is_a_bool_and_reads_one_variable() -> None:
    @dataclass
    class Wrong:
        n: int = setting(0, switch=True, help="not a bool")

    with pytest.raises(TypeError, match="switch=True is for a bool"):
        Table.of(Wrong)

    @dataclass
    class Env:
        quick: bool = setting(False, switch=True, help="smoke sizes")

    assert Table.of(Env, env_prefix="TEST_").option("quick").envs == ("TEST_QUICK",)


# --- help and the flags table--------------------------------------------------------------------

def test_serve_help_shows_each_default_unit_and_variable(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        cli.main(["serve", "--help"])
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert e.value.code == 0
    for o in Table.of(ServeConfig).options:
        assert f"{o.flag}" in out and f"${o.env}" in out, o.flag
    assert "[default 200 µs; $NERFGRAD_MAX_WAIT_US]" in out and "off: no gRPC server" in out


def _parser_of(command: list[str], monkeypatch: pytest.MonkeyPatch) -> argparse.ArgumentParser:
    """The parser a subcommand builds: stopped at its parse_args, before it does anything."""
    class Got(Exception):
        pass

    def grab(self: argparse.ArgumentParser, *args: object, **kw: object) -> None:
        raise Got(self)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", grab)
    with pytest.raises(Got) as e:
        cli.main(command)
    monkeypatch.undo()
    return e.value.args[0]


@pytest.mark.parametrize("words", sorted(cli.COMMANDS))
def test_every_flag_of_every_command_has_help(words: str, monkeypatch: pytest.MonkeyPatch) -> None:
    parser = _parser_of(words.split(), monkeypatch)
    undocumented = [a.option_strings or a.dest for a in parser._actions
                    if not isinstance(a, argparse._HelpAction) and not (a.help or "").strip()]
    assert not undocumented, f"nerfgrad {words}: no help text for {undocumented}"


@pytest.mark.slow  # a fresh interpreter
def test_markdown_is_what_the_module_prints() -> None:
    out = subprocess.run([sys.executable, "-m", "nerfgrad.settings", "--markdown"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout == Table.of(ServeConfig).markdown()
    lines = out.stdout.splitlines()
    assert lines[0] == "| flag | variable | default | meaning |"
    assert len(lines) == 2 + len(Table.of(ServeConfig).options)
    assert "| `--max-wait-us US` | `NERFGRAD_MAX_WAIT_US` | 200 µs |" in out.stdout


def test_the_configuration_flags_table_is_the_generated_one() -> None:
    """docs/configuration.md's flags table is `python -m nerfgrad.settings --markdown`'s output,
    between the markers."""
    text = CONFIGURATION.read_text()
    assert BEGIN in text and END in text, (f"docs/configuration.md needs its flags table between {BEGIN} and {END}: "
                                           "paste the output of `python -m nerfgrad.settings --markdown`")
    table = text.split(BEGIN, 1)[1].split(END, 1)[0]
    assert table.strip() == Table.of(ServeConfig).markdown().strip(), (
        "docs/configuration.md's flags table is stale: replace it with `python -m nerfgrad.settings --markdown`")
