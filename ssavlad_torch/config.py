"""The one config mechanism: YAML files read into nested dataclasses by one recursive loader.

Every config of the project (the sweep, the MRCLAM experiment, the synthetic world, codebook
training) is a dataclass whose fields are plain types, ``Literal`` choices, lists, tuples, dicts,
unions or further dataclasses. :func:`from_dict` converts a parsed YAML mapping into it:

- an unknown key, a missing required key or a value of the wrong type is a :class:`ConfigError`
  naming the key's full path (``filter.wsn.window: expected a number, got 'abc'``);
- a field typed :data:`ConfigPath` is a file or folder path: a relative one resolves against
  ``base_dir`` (:func:`load_config` passes the config file's folder), so a config runs from any
  working directory; one given with ``--set`` resolves against the current folder; ``~`` and
  ``$VARS`` expand;
- ``KEY=VALUE`` overrides (:func:`apply_overrides`, the CLI's ``--set``) address sections with
  dots and list items with their index (``datasets.0.path=/data/corridor``).

Everything is checked when the config is built, before any expensive work starts.

>>> from dataclasses import field, make_dataclass
>>> Wsn = make_dataclass("Wsn", [("window", float, 2.0)])
>>> Filter = make_dataclass("Filter", [("dt", float, 0.1), ("wsn", Wsn, field(default_factory=Wsn))])
>>> from_dict(Filter, {"wsn": {"window": 3}}, "filter")
Filter(dt=0.1, wsn=Wsn(window=3.0))
>>> try:
...     from_dict(Filter, {"wsn": {"window": "abc"}}, "filter")
... except ConfigError as e:
...     print(e)
filter.wsn.window: expected a number, got 'abc'
>>> apply_overrides({"datasets": [{"name": "a"}]}, ["datasets.0.name=b", "filter.dt=0.05"])
{'datasets': [{'name': 'b'}], 'filter': {'dt': 0.05}}
"""

from __future__ import annotations

import copy
import dataclasses
import os
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Callable, Literal, NamedTuple, TypeVar

import yaml

__all__ = ["ConfigError", "ConfigPath", "load_yaml", "from_dict", "apply_overrides", "load_config",
           "to_plain"]

T = TypeVar("T")


class ConfigError(ValueError):
    """A config that cannot be used: the message names the file and/or the key's full path."""


class ConfigFileNotFound(ConfigError, FileNotFoundError):
    """The config file does not exist."""


class _PathMarker:
    def __repr__(self) -> str:
        return "path"


_PATH = _PathMarker()
ConfigPath = Annotated[str, _PATH]
"""A path field: relative values resolve against the config file's folder."""


def load_yaml(path: str | os.PathLike) -> dict[str, Any]:
    """Read a YAML mapping; a missing file or a YAML syntax error names the file (and line)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigFileNotFound(f"config file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"{p}:{where} invalid YAML: {getattr(e, 'problem', e)}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def _describe(value: Any) -> str:
    return (repr(value) if isinstance(value, (str, int, float, bool)) or value is None
            else type(value).__name__)


_EXPECT = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _scalar(tp: type, value: Any, path: str) -> Any:
    ok = {
        bool: isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        float: isinstance(value, (int, float)) and not isinstance(value, bool),
        str: isinstance(value, str),
    }[tp]
    if not ok:
        raise ConfigError(f"{path}: expected {_EXPECT[tp]}, got {_describe(value)}")
    return float(value) if tp is float else value


class _Bases(NamedTuple):
    """Where relative paths resolve: ``file`` (the config file's folder), except for the keys set on
    the command line (``cli_keys``), which resolve against the current folder, as a user typing
    them expects."""

    file: Path | None
    cli_keys: frozenset[str] = frozenset()

    def resolve(self, value: str, path: str) -> str:
        p = Path(os.path.expandvars(os.path.expanduser(value)))
        if p.is_absolute():
            return str(p)
        on_cli = any(path == k or path.startswith(k + ".") for k in self.cli_keys)
        base = Path.cwd() if on_cli else self.file
        return str(p if base is None else base / p)


def _convert(tp: Any, value: Any, path: str, base_dir: _Bases) -> Any:
    """Convert a YAML value to the annotated type ``tp``, naming ``path`` in errors."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if origin is Annotated:
        out = _convert(args[0], value, path, base_dir)
        return base_dir.resolve(out, path) if _PATH in args[1:] and out is not None else out
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, path, base_dir)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arm in (a for a in args if a is not type(None)):
            try:
                return _convert(arm, value, path, base_dir)
            except ConfigError as e:
                errors.append(str(e).removeprefix(f"{path}: "))
        raise ConfigError(f"{path}: {' or '.join(dict.fromkeys(errors))}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{path}: expected one of {list(args)}, got {_describe(value)}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {_describe(value)}")
        if origin is list or (len(args) == 2 and args[1] is Ellipsis):
            items = [_convert(args[0], v, f"{path}.{i}", base_dir) for i, v in enumerate(value)]
            return items if origin is list else tuple(items)
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)}: {value!r}")
        return tuple(_convert(a, v, f"{path}.{i}", base_dir) for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {_describe(value)}")
        return {_scalar(str, k, f"{path}.{k}"): _convert(args[1], v, f"{path}.{k}", base_dir)
                for k, v in value.items()}
    if tp in _EXPECT:
        return _scalar(tp, value, path)
    raise TypeError(f"{path}: unsupported config type {tp!r}")


def from_dict(cls: type[T], data: Any, path: str = "", *, base_dir: str | os.PathLike | None = None,
              cli_keys: frozenset[str] = frozenset()) -> T:
    """Build dataclass ``cls`` from a mapping, recursively; missing keys take their defaults.

    Args:
        cls: the dataclass.
        data: the parsed mapping (None: all defaults).
        path: the section's key path, named in errors (``""``: the top level).
        base_dir: where relative :data:`ConfigPath` values resolve (None: left as written).
        cli_keys: keys set on the command line (``--set``): their relative paths resolve against
            the current folder instead.

    Raises:
        ConfigError: unknown key, missing required key, wrong type or a value the dataclass's
            own checks refuse, with the key's full path.
    """
    base = _Bases(Path(base_dir) if base_dir is not None else None, frozenset(cli_keys))
    return _build(cls, data, path, base)


def _build(cls: type[T], data: Any, path: str, base: _Bases) -> T:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'config'}: expected a mapping, got {_describe(data)}")
    hints = typing.get_type_hints(cls, include_extras=True)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    where = f"{path}." if path else ""
    for k in data:
        if k not in fields:
            raise ConfigError(f"{where}{k}: unknown key; allowed in {path or 'the top level'}: "
                              f"{sorted(fields)}")
    missing = [n for n, f in fields.items() if n not in data and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"{where}{missing[0]}: required key missing")
    kwargs = {k: _convert(hints[k], v, f"{where}{k}", base) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:
        msg = str(e)
        raise ConfigError(msg if not path or msg.startswith(path) else f"{path}: {msg}") from None


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` overrides of a config mapping (the CLI's ``--set``); returns a new mapping.

    The value is parsed as YAML (``null``, numbers, ``[16, 32]``, ``{a: 1}``). Dotted keys go into
    sections, created if absent; an integer part indexes a list (``datasets.0.path=...``).
    """
    out = copy.deepcopy(data)
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. filter.wsn.window=3")
        *parts, leaf = key.split(".")
        node: Any = out
        for i, part in enumerate(parts + [leaf]):
            here = ".".join(parts[:i] + [part]) if i < len(parts) else key
            last = i == len(parts)
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise ConfigError(f"--set {item!r}: {here}: no list item {part!r} "
                                      f"(the list has {len(node)})")
                idx: Any = int(part)
            elif isinstance(node, dict):
                idx = part
                if not last and not isinstance(node.get(part), (dict, list)):
                    if part in node and node[part] is not None:
                        raise ConfigError(f"--set {item!r}: {here} is not a section")
                    node[part] = {}
            else:
                raise ConfigError(f"--set {item!r}: {here} is not a section")
            if last:
                try:
                    node[idx] = yaml.safe_load(raw)
                except yaml.YAMLError as e:
                    raise ConfigError(f"--set {item!r}: invalid YAML value: {e}") from None
            else:
                node = node[idx]
    return out


def load_config(cls: type[T], path: str | os.PathLike | None = None, *, overrides: list[str] | None = None,
                data: dict[str, Any] | None = None, base_dir: str | os.PathLike | None = None,
                transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None) -> T:
    """Read a YAML file (or start from ``data``), apply ``--set`` overrides, build ``cls``.

    Args:
        cls: the config dataclass.
        path: the YAML file; relative :data:`ConfigPath` values resolve against its folder.
        overrides: ``KEY=VALUE`` strings (:func:`apply_overrides`).
        data: the mapping to start from instead of a file.
        base_dir: where relative paths resolve without a file (default: the current folder).
        transform: applied to the mapping before it is built (e.g. renamed keys).

    Raises:
        ConfigError: naming the file and the key's full path.
    """
    raw = load_yaml(path) if path is not None else dict(data or {})
    raw = apply_overrides(raw, list(overrides or []))
    cli_keys = frozenset(item.partition("=")[0] for item in overrides or [])
    if path is not None:
        base = Path(path).resolve().parent
    else:
        base = Path(base_dir) if base_dir is not None else Path.cwd()
    try:
        return from_dict(cls, transform(raw) if transform else raw, base_dir=base, cli_keys=cli_keys)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}" if path is not None else str(e)) from None


def to_plain(obj: Any) -> Any:
    """A dataclass config as plain nested dicts and lists (JSON / YAML serialisable)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    return obj
