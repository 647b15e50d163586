"""absl flags from config dataclasses, so each knob is written once.

A config is a frozen dataclass whose fields carry a trailing one-line comment, in the
multinerf style:

    steps: int = 1500  # optimisation steps.

`define_flags(Config, prefix="sdf_")` defines `--sdf_steps` with that comment as its
help, and `from_flags(Config, FLAGS, prefix="sdf_")` builds the config back. Nested
dataclass fields become their own prefix (`model: SDFModelConfig` -> `--sdf_model_kind`).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
from pathlib import Path
import re
import typing
from typing import Any

from absl import flags

_FIELD_COMMENT = re.compile(r"^\s*(\w+)\s*:[^#]*#\s*(.+?)\s*$")


def field_help(cls) -> dict[str, str]:
    """Trailing comments of the fields of dataclass `cls` and of the dataclasses it
    extends, by field name (the subclass's comment wins)."""
    helps = {}
    for klass in cls.__mro__:
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = inspect.getsource(klass)
        except (OSError, TypeError):
            continue
        for line in source.splitlines():
            match = _FIELD_COMMENT.match(line)
            if match:
                helps.setdefault(match.group(1), match.group(2))
    return helps


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def define_flags(cls, prefix: str = "", flag_values: flags.FlagValues = flags.FLAGS,
                 overrides: dict[str, Any] | None = None, defaults=None) -> None:
    """Defines one absl flag per (nested) field of dataclass `cls`.

    overrides: field name -> default, replacing the dataclass default for this script.
    defaults: the instance whose values are the flags' defaults (cls(): a nested
      field's defaults are its parent's default instance of it, not its class's).
    """
    helps = field_help(cls)
    types = _field_types(cls)
    overrides = overrides or {}
    defaults = cls() if defaults is None else defaults
    for f in dataclasses.fields(cls):
        name = prefix + f.name
        default = overrides.get(f.name, getattr(defaults, f.name))
        kind = types[f.name]
        help_text = helps.get(f.name, f.name)
        if dataclasses.is_dataclass(kind):
            define_flags(kind, prefix=name + "_", flag_values=flag_values, defaults=default)
        elif kind is bool:
            flags.DEFINE_boolean(name, default, help_text, flag_values=flag_values)
        elif kind is int:
            flags.DEFINE_integer(name, default, help_text, flag_values=flag_values)
        elif kind is float:
            flags.DEFINE_float(name, default, help_text, flag_values=flag_values)
        elif kind is str:
            flags.DEFINE_string(name, default, help_text, flag_values=flag_values)
        elif typing.get_origin(kind) is tuple:
            flags.DEFINE_list(name, [str(v) for v in default], help_text,
                              flag_values=flag_values)
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: no flag type for {kind}")


def from_flags(cls, flag_values: flags.FlagValues = flags.FLAGS, prefix: str = ""):
    """Builds dataclass `cls` from the flags that `define_flags` defined."""
    types = _field_types(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        name = prefix + f.name
        kind = types[f.name]
        if dataclasses.is_dataclass(kind):
            kwargs[f.name] = from_flags(kind, flag_values, prefix=name + "_")
        elif typing.get_origin(kind) is tuple:
            item = typing.get_args(kind)[0]
            kwargs[f.name] = tuple(item(v) for v in flag_values[name].value)
        else:
            kwargs[f.name] = flag_values[name].value
    return cls(**kwargs)


def to_dict(config) -> dict[str, Any]:
    """A JSON-able dict of a (nested) config dataclass."""
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def from_dict(cls, data: dict[str, Any]):
    """Inverse of `to_dict` for nested dataclasses (unknown keys are an error)."""
    types = _field_types(cls)
    kwargs = {}
    for key, value in data.items():
        if key not in types:
            raise KeyError(f"{cls.__name__} has no field '{key}'")
        kind = types[key]
        if dataclasses.is_dataclass(kind):
            kwargs[key] = from_dict(kind, value)
        elif typing.get_origin(kind) is tuple:
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)


def save_json(data: dict[str, Any], path: Path) -> None:
    """Writes `data` as indented JSON, creating parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")


def replace_path(config, dotted: str, value):
    """A copy of nested dataclass `config` with field `a.b.c` set to value."""
    head, _, rest = dotted.partition(".")
    if rest:
        return dataclasses.replace(config, **{head: replace_path(getattr(config, head), rest,
                                                                  value)})
    return dataclasses.replace(config, **{head: value})
