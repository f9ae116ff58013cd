"""Flags and ``NERFGRAD_*`` variables made from the config dataclasses, so each setting is typed once.

Why: a setting typed twice (in its dataclass and again in argparse) drifts: defaults disagree,
fields no flag reaches, error messages that have to guess which flag they are about. Here the
dataclass is the one source, and a command's flags are generated from it.

A command's settings are the fields of one root dataclass (``nerfgrad serve``: ServeConfig),
walked recursively: a field made with :func:`group` whose type is another config dataclass
(``ServeConfig.batch: BatchConfig``) adds that dataclass's fields, so adding a dataclass to a
command is one line in its root. Each leaf field, made with :func:`setting`, becomes

- a flag: ``--`` + the group's prefix + the field name with dashes (``max_wait_us`` ->
  ``--max-wait-us``), unless its metadata names another. Its type comes from the annotation:
  int, float, str, Path, bool (a pair ``--x`` / ``--no-x``; with ``switch=True`` the one flag
  ``--x`` that sets it), dict (a JSON object), and ``T | None`` (a word, "none" unless the field
  names another, stands for None). A field made with ``positional=True`` is a positional argument
  instead (a command's scene name), required unless it has a default;
- a variable (where the table has an ``env_prefix``): the prefix + the flag's name in upper case
  with underscores (``NERFGRAD_MAX_WAIT_US``), read when the flag is not given: a flag beats its
  variable, and an empty variable counts as unset. A boolean also reads ``NERFGRAD_NO_X`` (the
  variable of ``--no-x``), and takes 1/0, true/false, yes/no, on/off in any case;
- help text: the field's ``help``, its default with its unit, and its variable.

Values are converted here (a word that is not a number is a usage error naming the flag and the
variable), then the dataclasses check them in ``__post_init__`` with :func:`check`, against the
bounds their fields declare (``min``, ``max``, ``choices``). A rejected value raises
:class:`ConfigError`, whose ``field`` names the field; this module maps it back to the flag and the
variable it came from, and the command exits 2 saying both, never with a traceback.

``python -m nerfgrad.settings --markdown`` prints ``nerfgrad serve``'s table (flag, variable,
default, meaning) for docs/configuration.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import json
import math
import numbers
import os
import sys
import types
import typing
from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

#: The variables of ``nerfgrad serve``'s flags start with this.
ENV_PREFIX = "NERFGRAD_"
#: The root dataclass of ``nerfgrad serve`` (imported when needed: it pulls in the whole server).
SERVE_CONFIG = "nerfgrad.server:ServeConfig"

_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")
_KINDS: tuple[type, ...] = (bool, int, float, str, Path, dict)
#: An Option's default when its field has a default_factory (computed each time the dataclass is made).
FACTORY = object()


class ConfigError(ValueError):
    """A config dataclass rejected a value. ``field`` names the field, so the command line can
    name the flag and the variable it came from without reading the message."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


class UsageError(Exception):
    """A bad flag or variable: the command prints it with its usage and exits 2."""


# --- declaring settings ------------------------------------------------------------------------

def setting(default: Any = MISSING, *, help: str, unit: str | None = None, default_factory: Any = MISSING,
            min: float | None = None, max: float | None = None, choices: Sequence[str] | None = None,
            flag: str | None = None, env: str | None = None, metavar: str | None = None,
            none: str = "none", default_text: str | None = None, positional: bool = False,
            switch: bool = False) -> Any:
    """A dataclass field that is also a flag.

    ``help``: what it does, for ``--help`` and docs/configuration.md (the default, unit and variable are
    added). ``unit``: of the value (``"µs"``, ``"s"``, ``"bytes"``). ``min``/``max``/``choices``:
    what :func:`check` admits. ``flag``: the flag's name without ``--`` when it is not the field's
    name. ``env``: the variable's full name, even where the table reads no variables (e.g.
    ``NERFGRAD_DATA`` for a build command). ``none``: the word that means None for a ``T | None``
    field. ``default_text``: how to show a default that is computed (``default_factory``).
    ``positional``: a positional argument (``nerfgrad bake NAME``), named by ``metavar`` or the
    field's name, optional (``[NAME]``) where the field has a default. ``switch``: a boolean that
    is only ever turned on (``--quick``): one flag, no ``--no-x`` (where ``--no-x`` would be a
    flag of its own, as ``nerfgrad bake --no-report`` beside ``--report DIR``).
    """
    md = {"help": help, "unit": unit, "min": min, "max": max, "choices": tuple(choices) if choices else None,
          "flag": flag, "env": env, "metavar": metavar, "none": none, "default_text": default_text,
          "positional": positional, "switch": switch}
    return field(default=default, default_factory=default_factory, metadata={"setting": md})


def group(cls: type, *, title: str, prefix: str = "", bound: Mapping[str, str] | None = None) -> Any:
    """A dataclass field holding another config dataclass (its default: ``cls()``), whose fields
    become flags too, under ``title`` in ``--help``, with ``prefix`` before their flag names.

    ``bound``: fields of ``cls`` that the parent sets from its own fields (``{"port":
    "grpc_port"}``: ServeConfig hands its ``grpc_port`` to GrpcConfig.port), so they get no flag
    of their own; the code that builds the final ``cls`` does the handing."""
    return field(default_factory=cls, metadata={"group": {"title": title, "prefix": prefix,
                                                          "bound": dict(bound or {})}})


def check(obj: Any) -> None:
    """Check every field of a config dataclass against its annotation (an int field takes an
    integer, not a bool; a float field a finite number where it has bounds) and the ``min``,
    ``max`` and ``choices`` its :func:`setting` declares (None passes, for ``T | None`` fields);
    call it from ``__post_init__``. Raises :class:`ConfigError` naming the first bad field."""
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        md = f.metadata.get("setting")
        value = getattr(obj, f.name)
        if md is None or value is None:
            continue
        lo, hi, choices = md["min"], md["max"], md["choices"]
        if choices is not None and value not in choices:
            raise ConfigError(f.name, f"{f.name} must be one of {', '.join(choices)}, got {value!r}")
        kind, _ = _kind(hints[f.name], f"{type(obj).__name__}.{f.name}")
        if kind is dict and not isinstance(value, dict):
            raise ConfigError(f.name, f"{f.name} must be a JSON object, got {value!r}")
        if kind not in (int, float):
            continue
        integer = kind is int
        what = "an integer" if integer else "a number"
        bounds = (f" between {lo} and {hi}" if lo is not None and hi is not None
                  else f" >= {lo}" if lo is not None else f" <= {hi}" if hi is not None else "")
        ok = (not isinstance(value, bool) and isinstance(value, numbers.Integral if integer else numbers.Real)
              and (integer or not bounds or math.isfinite(value))
              and (lo is None or value >= lo) and (hi is None or value <= hi))
        if not ok:
            raise ConfigError(f.name, f"{f.name} must be {what}{bounds}, got {value!r}")


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


# --- the table ---------------------------------------------------------------------------------

FieldPath = tuple[str, ...]  # field names from the root dataclass, e.g. ("batch", "max_wait_us")


@dataclass(frozen=True)
class Option:
    """One leaf field of a root dataclass, as a flag and (maybe) a variable."""

    path: FieldPath
    kind: type  # bool, int, float, str, Path or dict (a JSON object)
    optional: bool  # the annotation admits None
    flag: str  # "--max-wait-us"; a positional's name ("name")
    envs: tuple[str, ...]  # ("NERFGRAD_MAX_WAIT_US",); a boolean's: (NERFGRAD_X, NERFGRAD_NO_X); () for none
    default: Any  # MISSING: required; FACTORY: computed when the dataclass is made (see default_text)
    group: str | None  # the --help section; None: the command's own options
    meta: Mapping[str, Any]

    @property
    def env(self) -> str | None:
        """The variable of the flag (of ``--x``, for a boolean)."""
        return self.envs[0] if self.envs else None

    @property
    def dest(self) -> str:
        return "setting:" + ".".join(self.path)

    @property
    def required(self) -> bool:
        return self.default is MISSING

    @property
    def positional(self) -> bool:
        return bool(self.meta["positional"])

    @property
    def switch(self) -> bool:
        """A boolean with the one flag ``--x`` (store_true), no ``--no-x``."""
        return self.kind is bool and bool(self.meta["switch"])

    @property
    def negative(self) -> str:
        """A boolean's ``--no-x`` flag."""
        return "--no-" + self.flag[2:]

    @property
    def metavar(self) -> str | None:
        if self.kind is bool:
            return None
        if self.meta["metavar"]:
            return self.meta["metavar"]
        if self.meta["choices"]:
            return "{" + ",".join(self.meta["choices"]) + "}"
        if self.positional:
            return self.flag
        by_unit = {"s": "SECONDS", "µs": "US", "bytes": "BYTES"}
        return by_unit.get(self.meta["unit"]) or {int: "N", float: "X", str: "TEXT", Path: "PATH",
                                                  dict: "JSON"}[self.kind]

    def convert(self, text: str, source: str) -> Any:
        """The value a flag's or a variable's text stands for; ``source`` names where it came
        from, for the error."""
        if self.optional and text.strip().lower() == self.meta["none"]:
            return None
        if self.kind is bool:
            word = text.strip().lower()
            if word in _TRUE or word in _FALSE:
                return word in _TRUE
            raise UsageError(f"{source}: {text!r} is not a boolean: give one of {'/'.join(_TRUE)} or "
                             f"{'/'.join(_FALSE)}{self._also(source)}")
        if self.kind is dict:
            try:
                value = json.loads(text)
            except json.JSONDecodeError as e:
                raise UsageError(f"{source} is not JSON: {e}{self._also(source)}") from None
            if not isinstance(value, dict):
                raise UsageError(f"{source}: {text!r} is not a JSON object{self._also(source)}")
            return value
        try:
            return self.kind(text)
        except ValueError:
            word = {int: "an integer", float: "a number"}[self.kind]
            none = f" or {self.meta['none']!r}" if self.optional else ""
            raise UsageError(f"{source}: {text!r} is not {word}{none}{self._also(source)}") from None

    def _also(self, source: str) -> str:
        """Names the other way to give this setting, so an error names both flag and variable."""
        other = self.env if source.startswith("--") else self.flag
        return f" ({'variable' if source.startswith('--') else 'flag'} {other})" if other else ""

    def default_text(self) -> str:
        if self.meta["default_text"] is not None:
            return self.meta["default_text"]
        return "required" if self.default is MISSING else self.show(self.default)

    def show(self, value: Any) -> str:
        """A value as the command line writes it, with its unit."""
        if value is None:
            return self.meta["none"]
        if isinstance(value, bool):
            return "on" if value else "off"
        if isinstance(value, dict):
            return json.dumps(value)
        text = f"{value:g}" if isinstance(value, float) else str(value)
        if self.meta["unit"] == "bytes" and isinstance(value, int) and value >= 1 << 20 and not value % (1 << 20):
            return f"{text} bytes ({value >> 20} MiB)"
        return f"{text} {self.meta['unit']}" if self.meta["unit"] else text

    def help_text(self) -> str:
        """--help's text: what it does, then [its default; its variable(s)]."""
        if self.positional and self.required:  # argparse's usage line says it is required
            return self.meta["help"]
        parts = [] if self.switch and self.default is False else [  # a switch is off unless given
            "required" if self.required else f"default {self.default_text()}"]
        parts += [" / ".join(f"${e}" for e in self.envs)] if self.env else []
        return f"{self.meta['help']} [{'; '.join(parts)}]" if parts else self.meta["help"]


def _kind(annotation: Any, where: str) -> tuple[type, bool]:
    """(kind, optional) of a field's annotation: ``int``, ``int | None``, ``Optional[Path]``."""
    optional = False
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        optional = len(args) < len(typing.get_args(annotation))
        if len(args) != 1:
            raise TypeError(f"{where}: a setting's type must be one type or that type | None, got {annotation}")
        annotation = args[0]
    if annotation not in _KINDS:
        raise TypeError(f"{where}: settings are int, float, str, bool, Path or dict (or one of them | None), "
                        f"got {annotation}")
    return annotation, optional


@dataclass(frozen=True)
class Table:
    """Every setting of one root dataclass: field -> flag -> variable."""

    root: type
    options: tuple[Option, ...]
    bound: Mapping[FieldPath, FieldPath]  # a field the parent sets -> the field it is set from
    groups: Mapping[FieldPath, type]  # path of each group field -> its dataclass

    @staticmethod
    def of(root: type, *, env_prefix: str | None = ENV_PREFIX) -> "Table":
        """Walk ``root``'s fields (and its groups'). ``env_prefix`` None: no variables, except
        those a field names itself (``env=``)."""
        options: list[Option] = []
        bound: dict[FieldPath, FieldPath] = {}
        groups: dict[FieldPath, type] = {}

        def walk(cls: type, path: FieldPath, prefix: str, title: str | None) -> None:
            hints = _hints(cls)
            for f in dataclasses.fields(cls):
                if not f.init:
                    continue
                where, p = f"{cls.__name__}.{f.name}", path + (f.name,)
                if "group" in f.metadata:
                    g = f.metadata["group"]
                    sub = hints[f.name]
                    groups[p] = sub
                    for name, to in g["bound"].items():
                        bound[p + (name,)] = path + (to,)
                    walk(sub, p, prefix + g["prefix"], g["title"])
                    continue
                md = f.metadata.get("setting")
                if md is None:
                    raise TypeError(f"{where} is neither a setting() nor a group(): give it help text")
                if p in bound:
                    continue
                kind, optional = _kind(hints[f.name], where)
                if md["switch"] and kind is not bool:
                    raise TypeError(f"{where}: switch=True is for a bool field")
                if md["positional"]:  # named as argparse names a positional: its metavar or its field
                    name = md["metavar"] or f.name
                else:
                    name = md["flag"] or prefix + f.name.replace("_", "-")
                upper = name.upper().replace("-", "_")
                if md["env"]:  # a variable named in full: just that one
                    envs: tuple[str, ...] = (md["env"],)
                elif env_prefix is None or md["positional"]:
                    envs = ()
                elif kind is bool and not md["switch"]:  # --x reads <prefix>X, and --no-x <prefix>NO_X
                    envs = (env_prefix + upper, env_prefix + "NO_" + upper)
                else:
                    envs = (env_prefix + upper,)
                default = (f.default if f.default is not MISSING
                           else MISSING if f.default_factory is MISSING else FACTORY)
                if default is FACTORY and md["default_text"] is None:
                    raise TypeError(f"{where}: a computed default needs default_text= to show in --help")
                flag = name if md["positional"] else "--" + name
                options.append(Option(p, kind, optional, flag, envs, default, title, md))

        walk(root, (), "", None)
        options.sort(key=lambda o: o.group is not None)  # the command's own options first, then each group
        table = Table(root, tuple(options), bound, groups)
        for p, to in bound.items():
            table.option(to)  # a field bound to a field that is no option is a mistake in the table
        seen: dict[str, FieldPath] = {}
        for o in table.options:
            for name in (o.flag, *o.envs, *([o.negative] if o.kind is bool and not o.switch else [])):
                if seen.setdefault(name, o.path) != o.path:
                    raise TypeError(f"{name} is the flag or variable of both {seen[name]} and {o.path}")
        return table

    def option(self, path: FieldPath | str) -> Option:
        path = tuple(path.split(".")) if isinstance(path, str) else path
        path = self.bound.get(path, path)
        for o in self.options:
            if o.path == path:
                return o
        raise KeyError(f"{self.root.__name__} has no setting {'.'.join(path)}")

    # --- argparse ---

    def add_to(self, parser: argparse.ArgumentParser) -> None:
        """Add every option to ``parser`` (groups as argument groups). Flags not given stay out of
        the namespace (default SUPPRESS), so :meth:`parse_args` knows what the command line set."""
        sections: dict[str | None, Any] = {None: parser}
        for o in self.options:
            if o.group not in sections:
                sections[o.group] = parser.add_argument_group(o.group)
            help_ = o.help_text().replace("%", "%%")
            if o.positional:  # argparse takes a positional's dest from its first argument
                sections[o.group].add_argument(o.dest, metavar=o.flag, nargs=None if o.required else "?",
                                               default=argparse.SUPPRESS, help=help_)
            elif o.switch:
                sections[o.group].add_argument(o.flag, dest=o.dest, action="store_true",
                                               default=argparse.SUPPRESS, help=help_)
            elif o.kind is bool:
                sections[o.group].add_argument(o.flag, dest=o.dest, action=argparse.BooleanOptionalAction,
                                               default=argparse.SUPPRESS, help=help_)
            else:  # required where no variable can stand in for it: argparse's usage shows it so
                sections[o.group].add_argument(o.flag, dest=o.dest, metavar=o.metavar, default=argparse.SUPPRESS,
                                               required=o.required and not o.envs, help=help_)

    def parse_args(self, parser: argparse.ArgumentParser, argv: Sequence[str] | None = None,
                   environ: Mapping[str, str] | None = None) -> tuple[Any, argparse.Namespace]:
        """Parse ``argv`` with ``parser`` (to which :meth:`add_to` has added the options) and the
        environment; returns (the root dataclass, the namespace of the parser's other
        arguments). A bad value exits 2 through ``parser.error``, naming its flag and variable."""
        ns = parser.parse_args(argv)
        given = {o.path: getattr(ns, o.dest) for o in self.options if hasattr(ns, o.dest)}
        rest = argparse.Namespace(**{k: v for k, v in vars(ns).items() if not k.startswith("setting:")})
        try:
            return self.build(given, os.environ if environ is None else environ), rest
        except UsageError as e:
            parser.error(str(e))
            raise  # unreachable: parser.error exits

    def build(self, flags: Mapping[FieldPath, Any], environ: Mapping[str, str]) -> Any:
        """The root dataclass from flag values (text, or bool for a boolean; keyed by path), the
        variables of the options that no flag set, and the defaults. Raises UsageError."""
        values: dict[FieldPath, Any] = {}
        sources: dict[FieldPath, str] = {}
        for o in self.options:
            if o.path in flags:
                raw = flags[o.path]
                values[o.path] = raw if o.kind is bool else o.convert(raw, o.flag)
                sources[o.path] = f"from {o.flag}" + (f"; variable {o.env}" if o.env else "")
            elif (found := self._from_env(o, environ)) is not None:
                values[o.path], sources[o.path] = found
            elif o.required:
                how = f"{o.flag} {o.metavar}" + (f" or set {o.env}" if o.env else "")
                raise UsageError(f"{o.flag} is required: give {how}")
        return self._make(self.root, (), values, sources)

    def _from_env(self, o: Option, environ: Mapping[str, str]) -> tuple[Any, str] | None:
        found = [(n, environ[n]) for n in o.envs if environ.get(n, "") != ""]
        if not found:
            return None
        if len(found) > 1:
            raise UsageError(f"{found[0][0]} and {found[1][0]} are both set: set one of them (flag {o.flag})")
        name, text = found[0]
        value = o.convert(text, name)
        if name != o.env:  # NERFGRAD_NO_X
            value = not value
        return value, f"from {name}={text!r}; flag {o.flag}"

    def _make(self, cls: type, path: FieldPath, values: Mapping[FieldPath, Any],
              sources: Mapping[FieldPath, str]) -> Any:
        kwargs = {}
        for f in dataclasses.fields(cls):
            p = path + (f.name,)
            if p in self.groups:
                kwargs[f.name] = self._make(self.groups[p], p, values, sources)
            elif p in values:
                kwargs[f.name] = values[p]
        try:
            return cls(**kwargs)
        except ConfigError as e:
            p = path + (e.field,)
            try:
                o = self.option(p)
            except KeyError:
                raise UsageError(f"{e} ({cls.__name__}.{e.field})") from None
            where = sources.get(o.path) or f"the default; flag {o.flag}" + (f", variable {o.env}" if o.env else "")
            raise UsageError(f"{e} ({where})") from None
        except (TypeError, ValueError) as e:  # a rule that names no field: still a usage error, not a traceback
            raise UsageError(f"{cls.__name__}: {e}") from None

    # --- documentation ---

    def markdown(self) -> str:
        """The table as markdown: flag | variable | default | meaning (docs/configuration.md's flags table)."""
        rows = ["| flag | variable | default | meaning |", "| --- | --- | --- | --- |"]
        for o in self.options:
            flag = (f"`{o.flag}`" if o.positional or o.switch else f"`{o.flag}`, `{o.negative}`" if o.kind is bool
                    else f"`{o.flag} {o.metavar}`")
            env = ", ".join(f"`{e}`" for e in o.envs) or "-"
            cells = [flag, env, o.default_text(), o.meta["help"]]
            rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
        return "\n".join(rows) + "\n"


def leaf_fields(root: type) -> list[FieldPath]:
    """The path of every init field of ``root`` and of its groups' dataclasses (what a table must
    cover: each one an option or bound to one)."""
    out: list[FieldPath] = []

    def walk(cls: type, path: FieldPath) -> None:
        hints = _hints(cls)
        for f in dataclasses.fields(cls):
            if not f.init:
                continue
            if "group" in f.metadata:
                walk(hints[f.name], path + (f.name,))
            else:
                out.append(path + (f.name,))

    walk(root, ())
    return out


def resolve(target: str) -> Any:
    """``"module:attr"`` -> the attribute, imported now: the one late binding by name (settings roots
    here, cli's command table, server's side servers)."""
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def _main(argv: Iterable[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nerfgrad.settings",
                                 description="Print a command's settings table (default: nerfgrad serve's).")
    ap.add_argument("--markdown", action="store_true", required=True,
                    help="the markdown table of flag | variable | default | meaning (docs/configuration.md's)")
    ap.add_argument("--root", default=SERVE_CONFIG, help=f"the root dataclass, module:Class (default {SERVE_CONFIG})")
    a = ap.parse_args(None if argv is None else list(argv))
    sys.stdout.write(Table.of(resolve(a.root)).markdown())
    return 0


if __name__ == "__main__":
    # run through the imported module, so the table's classes and this module's ConfigError are one
    _run: Callable[[], int] = importlib.import_module("nerfgrad.settings")._main
    sys.exit(_run())
