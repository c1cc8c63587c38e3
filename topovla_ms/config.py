"""Dataclass configs from YAML files, dicts and `key.sub=value` overrides, with errors that name the key.

Every stage describes its settings as a (possibly nested) dataclass. `load_config` builds one from a YAML
preset, then applies command-line overrides, and refuses unknown keys and ill-typed values instead of
silently ignoring them: a typo in a preset must not quietly fall back to a default.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar, Union

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or override that does not match its dataclass."""


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Convert a YAML/CLI value to the annotated type `tp`, or raise ConfigError naming `where`."""
    if tp is Any:
        return value
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as e:
                errors.append(e)
        if len(errors) == 1:  # `X | None`: X's own error says more (a nested section's key)
            raise errors[0]
        names = [getattr(a, "__name__", str(a)) for a in args]
        raise ConfigError(f"{where}: {value!r} matches none of {' | '.join(names)}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if _is_dataclass_type(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return _build(tp, value, where)
    if origin in (list, tuple, Sequence) or tp in (list, tuple):
        if isinstance(value, str) or not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if (origin is tuple or tp is tuple) else out
    if origin in (dict, Mapping) or tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        vt = args[1] if len(args) == 2 else Any
        return {k: _coerce(v, vt, f"{where}.{k}") for k, v in value.items()}
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected a bool, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise ConfigError(f"{where}: expected an int, got {value!r}")
        try:
            return int(value)
        except ValueError:
            raise ConfigError(f"{where}: expected an int, got {value!r}") from None
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise ConfigError(f"{where}: expected a float, got {value!r}")
        try:
            return float(value)
        except ValueError:
            raise ConfigError(f"{where}: expected a float, got {value!r}") from None
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is Path:
        return Path(value)
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}")
    return value


def _build(cls: type[T], data: Mapping[str, Any], where: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where or cls.__name__}: unknown key(s) {unknown}; valid keys: {sorted(fields)}")
    required = [
        n
        for n, f in fields.items()
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING and n not in data
    ]
    if required:
        raise ConfigError(f"{where or cls.__name__}: needs {', '.join(required)} (no default)")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as e:  # a required field without a value
        raise ConfigError(f"{where or cls.__name__}: {e}") from None
    except ConfigError:
        raise
    except ValueError as e:  # a __post_init__ check: name the section it is about
        raise ConfigError(f"{where}: {e}" if where else str(e)) from None


def build(cls: type[T], data: Mapping[str, Any], where: str = "") -> T:
    """`cls(**data)` with every key checked (unknown keys and wrong types raise ConfigError naming
    `where.key` and the expected type)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where or cls.__name__}: expected a mapping, got {type(data).__name__}")
    return _build(cls, data, where)


def check_fields(cls: type, data: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """`data` with each key checked against dataclass `cls`'s fields and converted to its annotated type,
    without constructing `cls` (for classes with their own `from_dict`)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where or cls.__name__}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise ConfigError(f"{where or cls.__name__}: unknown key(s) {unknown}; valid keys: {sorted(fields)}")
    return {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}


def set_path(tree: dict, dotted: str, value: Any) -> None:
    """`tree["a"]["b"] = value` for `dotted = "a.b"`, starting absent (or null) sections."""
    _set_path(tree, dotted, value)


def apply_overrides(tree: Mapping[str, Any], overrides: Sequence[str] | Mapping[str, Any] | None) -> dict[str, Any]:
    """A copy of the plain `tree` with `--set a.b=c` overrides applied (values parsed as YAML)."""
    import copy

    out = copy.deepcopy(dict(tree))
    for key, value in parse_overrides(overrides).items():
        _set_path(out, key, value)
    return out


def read_yaml(path: str | Path) -> dict[str, Any]:
    """A YAML config file's top-level mapping; a missing, empty, unparsable or non-mapping file is one line
    naming the file (an empty file is a mistake, a wrong path or a truncated copy, not "all defaults")."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        loaded = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {' '.join(str(e).split())}") from None
    if loaded is None:
        raise ConfigError(f"{path}: the config file is empty")
    if not isinstance(loaded, Mapping):
        raise ConfigError(f"{path}: the top level must be a mapping, got {type(loaded).__name__}")
    return dict(loaded)


def check_exists(paths: Any, where: str, *, kind: str = "path") -> None:
    """Every input path named by the config key `where` (one path or a list) exists, else one ConfigError
    naming the key and the path: a typo in a data folder is found at load, not after model set-up."""
    items = [paths] if isinstance(paths, (str, Path)) else list(paths or [])
    for i, p in enumerate(items):
        if not Path(p).exists():
            key = where if isinstance(paths, (str, Path)) else f"{where}[{i}]"
            raise ConfigError(f"{key}: {kind} {p} does not exist")


def _set_path(tree: dict, dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = tree
    for k in keys[:-1]:
        nxt = node.get(k)
        if nxt is None:
            nxt = node[k] = {}
        if not isinstance(nxt, dict):
            raise ConfigError(f"override {dotted!r}: {k!r} is not a section")
        node = nxt
    node[keys[-1]] = value


def add_set_argument(parser: Any, example: str, *, what: str = "field", dest: str = "overrides") -> None:
    """The one ``--set KEY=VALUE`` flag of every command (repeatable, dotted keys for nested sections,
    values parsed as YAML by `parse_overrides`); ``example`` is shown in the help."""
    parser.add_argument(
        "--set",
        dest=dest,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override any {what}, e.g. --set {example}",
    )


def parse_overrides(overrides: Sequence[str] | Mapping[str, Any] | None) -> dict[str, Any]:
    """`["a.b=3", "c=[1, 2]"]` -> `{"a.b": 3, "c": [1, 2]}`; values are parsed as YAML scalars."""
    if overrides is None:
        return {}
    if isinstance(overrides, Mapping):
        return dict(overrides)
    out: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key:
            raise ConfigError(f"override {item!r} has an empty key")
        try:
            out[key] = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError:  # not YAML (`a: b`): the string itself, its type checked with its section
            out[key] = raw
    return out


def to_dict(cfg: Any) -> dict[str, Any]:
    """A dataclass config as plain YAML/JSON-able data (paths as strings, tuples as lists)."""

    def conv(x: Any) -> Any:
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, (list, tuple)):
            return [conv(v) for v in x]
        if isinstance(x, Mapping):
            return {str(k): conv(v) for k, v in x.items()}
        if isinstance(x, Path):
            return str(x)
        return x

    return conv(cfg)


def load_config(
    cls: type[T],
    path_or_dict: str | Path | Mapping[str, Any] | None = None,
    overrides: Sequence[str] | Mapping[str, Any] | None = None,
) -> T:
    """Build dataclass `cls` from a YAML file or dict, then apply dotted `overrides` (`"a.b=1"` or a dict).

    Missing keys keep the dataclass defaults; unknown keys and wrong types raise `ConfigError` naming
    the file and key.
    """
    if not _is_dataclass_type(cls):
        raise TypeError(f"load_config needs a dataclass type, got {cls!r}")
    source = "<dict>"
    if path_or_dict is None:
        data: dict[str, Any] = {}
    elif isinstance(path_or_dict, Mapping):
        data = to_dict(dict(path_or_dict))
    else:
        source = str(path_or_dict)
        data = read_yaml(path_or_dict)
    for key, value in parse_overrides(overrides).items():
        _set_path(data, key, value)
    try:
        return _build(cls, data, "")
    except ConfigError as e:
        if source == "<dict>":
            raise
        raise ConfigError(f"{source}: {e}") from None


def save_config(cfg: Any, path: str | Path) -> None:
    """Write a dataclass config as YAML (what `load_config` reads back)."""
    Path(path).write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
