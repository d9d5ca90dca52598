"""Python config files -> frozen dataclass trees; `--set key=value` overrides; resolved configs as JSON and back.

A config file is plain Python that assigns a frozen dataclass instance to the module-level name `config`:

    # configs/baselines/constant_velocity.py
    from ddeval_plugins.baselines.configs import ConstantVelocityConfig
    config = ConstantVelocityConfig()

A misspelt field is a TypeError when the file runs (dataclasses reject unknown keyword arguments); a misspelt
override is a ConfigError that suggests the closest field. Every dataclass in a resolved JSON records its class as
"module:QualName", so a checkpoint's config can be rebuilt without the file (`config_from_dict`).
"""
from __future__ import annotations

import ast
import dataclasses
import difflib
import importlib
import importlib.util
import math
import os
import traceback
import typing
from typing import Any, Dict, Iterable, List

from ddeval.errors import DdevalError

CLASS_KEY = "__class__"


class ConfigError(DdevalError):
    """A config file or override is not valid; the message says what was expected and how to fix it."""


def load_config(path: str, overrides: Iterable[str] = ()) -> Any:
    """Run the config file at `path`, take its `config` object and apply `key=value` overrides."""
    if not os.path.isfile(path):
        found = "a directory" if os.path.isdir(path) else "no file (not found)"
        raise ConfigError(f"config file {path}: expected a .py config file, found {found}; pass the path of a "
                          f".py config (see configs/)")
    module = _run_config_file(path)
    if not hasattr(module, "config"):
        raise ConfigError(f"config file {path}: expected a module-level `config = ...`, found none; assign the "
                          f"config object to the name `config`")
    config = module.config
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        found = f"the class {config.__name__}" if isinstance(config, type) else type(config).__name__
        raise ConfigError(f"config file {path}: expected `config` to be a dataclass instance, found {found}; "
                          f"e.g. config = Experiment(model=...)")
    for item in overrides:
        config = apply_override(config, item)
    validate_config(config)
    return config


def _run_config_file(path: str) -> Any:
    """Execute the config file as a fresh module; whatever goes wrong in it is a :class:`ConfigError` naming the
    file and the line."""
    spec = importlib.util.spec_from_file_location(f"ddeval_config_{abs(hash(os.path.abspath(path)))}", path)
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    try:
        spec.loader.exec_module(module)  # type: ignore[union-attr]
    except SyntaxError as exc:
        raise ConfigError(f"config file {path}: expected valid Python, found a syntax error at line {exc.lineno}: "
                          f"{exc.msg}; fix the file") from None
    except ImportError as exc:
        raise ConfigError(f"config file {path}: expected its imports to resolve, found {type(exc).__name__} at "
                          f"{_line_in(exc, path)}: {exc}; fix the import, or install the package "
                          f"(`pip install -e .` makes ddeval_plugins importable)") from None
    except Exception as exc:  # its own code failed: a TypeError for an unknown config field, a NameError, ...
        raise ConfigError(f"config file {path}: expected a file that runs, found {type(exc).__name__} at "
                          f"{_line_in(exc, path)}: {exc}; fix the file") from None
    return module


def _line_in(exc: BaseException, path: str) -> str:
    """'line N' of the deepest traceback frame in the config file ``path``."""
    frames = [f for f in traceback.extract_tb(exc.__traceback__)
              if os.path.abspath(f.filename) == os.path.abspath(path)]
    return f"line {frames[-1].lineno}" if frames else "import"


# ------------------------------------------------------------------------------------------------ value ranges
def validate_config(config: Any) -> None:
    """Run the ``validate()`` of every dataclass in the tree; the problems, each prefixed with its key path
    (``train.iterations: expected a positive integer, found -5``), are one :class:`ConfigError`.

    A config dataclass's ``validate(self) -> List[str]`` returns ``"field: expected ..., found ..."`` lines; the
    helpers :func:`positive`, :func:`non_negative` and :func:`in_range` build them.
    """
    problems = list(_problems(config, ""))
    if problems:
        shown = "; ".join(problems[:4]) + (f"; (+{len(problems) - 4} more)" if len(problems) > 4 else "")
        raise ConfigError(f"{shown}; fix the config file or its --set override")


def _problems(node: Any, prefix: str) -> Iterable[str]:
    if dataclasses.is_dataclass(node) and not isinstance(node, type):
        check = getattr(node, "validate", None)
        if callable(check):
            yield from (prefix + line for line in check())
        for f in dataclasses.fields(node):
            yield from _problems(getattr(node, f.name), f"{prefix}{f.name}.")
    elif isinstance(node, (list, tuple)):
        for i, item in enumerate(node):
            yield from _problems(item, f"{prefix}{i}.")


def positive(node: Any, *names: str) -> List[str]:
    """Problems of the fields ``names`` of ``node`` that are not numbers > 0 (integers where the value is an int)."""
    return [p for name in names for p in _range_problem(node, name, 0, None, low_open=True)]


def non_negative(node: Any, *names: str) -> List[str]:
    """Problems of the fields ``names`` of ``node`` that are not numbers >= 0."""
    return [p for name in names for p in _range_problem(node, name, 0, None, low_open=False)]


def in_range(node: Any, name: str, low: float, high: float, low_open: bool = False) -> List[str]:
    """The problem of field ``name`` of ``node`` when it lies outside [low, high] (or (low, high])."""
    return _range_problem(node, name, low, high, low_open)


def _range_problem(node: Any, name: str, low: float, high: Any, low_open: bool) -> List[str]:
    value = getattr(node, name)
    is_int = isinstance(value, int) and not isinstance(value, bool)
    if not is_int and not (isinstance(value, float) and math.isfinite(value)):
        return [f"{name}: expected a finite number, found {value!r}"]
    ok = (value > low if low_open else value >= low) and (high is None or value <= high)
    if ok:
        return []
    if high is not None:
        expected = f"a value in {'(' if low_open else '['}{low}, {high}]"
    elif is_int:
        expected = "a positive integer" if low_open and low == 0 else f"an integer >= {low}"
    else:
        expected = "a positive number" if low_open and low == 0 else f"a number >= {low}"
    return [f"{name}: expected {expected}, found {value!r}"]


def apply_override(config: Any, item: str) -> Any:
    """Return `config` with one `dotted.key=literal` override applied (the value is type-checked)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected key=value, e.g. train.lr=3e-4")
    key, text = item.split("=", 1)
    return _replace_path(config, key.strip().split("."), text.strip(), key.strip())


def _replace_path(node: Any, parts: List[str], text: str, full_key: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(node)}
    name = parts[0]
    if name not in fields:
        close = difflib.get_close_matches(name, fields, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else f"; valid keys: {', '.join(sorted(fields))}"
        raise ConfigError(f"--set {full_key}: unknown key '{name}' in {type(node).__name__}{hint}")
    current = getattr(node, name)
    if len(parts) > 1:
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"--set {full_key}: '{name}' is a {type(current).__name__}, not a config section")
        return dataclasses.replace(node, **{name: _replace_path(current, parts[1:], text, full_key)})
    hints = typing.get_type_hints(type(node))
    value = _parse_value(text, hints.get(name, type(current)), full_key)
    return dataclasses.replace(node, **{name: value})


def _parse_value(text: str, annotation: Any, key: str) -> Any:
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        value = text  # a bare word is a string
    if isinstance(value, str) and value.lower() in ("true", "false") and not _matches(value, annotation):
        value = value.lower() == "true"  # JSON / YAML spelling of a bool, where the field takes no string
    if not _matches(value, annotation):
        raise ConfigError(f"--set {key}: expected {_type_name(annotation)}, found {value!r}")
    if annotation is float and isinstance(value, int):
        value = float(value)
    if _origin(annotation) is tuple and isinstance(value, list):
        value = tuple(value)
    return value


def _origin(annotation: Any) -> Any:
    return typing.get_origin(annotation) or annotation


def _matches(value: Any, annotation: Any) -> bool:
    origin = _origin(annotation)
    if annotation is Any:
        return True
    if origin is typing.Union:
        return any(_matches(value, a) for a in typing.get_args(annotation))
    if annotation is type(None):
        return value is None
    if annotation is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin in (tuple, list):
        return isinstance(value, (tuple, list))
    if origin is typing.Literal:
        return value in typing.get_args(annotation)
    return isinstance(value, origin) if isinstance(origin, type) else True


def _type_name(annotation: Any) -> str:
    return getattr(annotation, "__name__", None) or str(annotation).replace("typing.", "")


def config_to_dict(config: Any) -> Any:
    """A JSON-serialisable copy of a config tree; every dataclass records its class under '__class__'."""
    if dataclasses.is_dataclass(config):
        out: Dict[str, Any] = {CLASS_KEY: f"{type(config).__module__}:{type(config).__qualname__}"}
        for f in dataclasses.fields(config):
            out[f.name] = config_to_dict(getattr(config, f.name))
        return out
    if isinstance(config, (list, tuple)):
        return [config_to_dict(v) for v in config]
    if isinstance(config, dict):
        return {str(k): config_to_dict(v) for k, v in config.items()}
    return config


def config_from_dict(data: Any) -> Any:
    """Rebuild a config tree written by `config_to_dict` (imports the recorded classes)."""
    if isinstance(data, dict) and CLASS_KEY in data:
        module_name, qualname = data[CLASS_KEY].split(":")
        cls: Any = importlib.import_module(module_name)
        for part in qualname.split("."):
            cls = getattr(cls, part)
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for key, value in data.items():
            if key == CLASS_KEY:
                continue
            value = config_from_dict(value)
            if _origin(hints.get(key)) is tuple and isinstance(value, list):
                value = tuple(value)
            kwargs[key] = value
        return cls(**kwargs)
    if isinstance(data, list):
        return [config_from_dict(v) for v in data]
    if isinstance(data, dict):
        return {k: config_from_dict(v) for k, v in data.items()}
    return data
