"""Turning Hydra / OmegaConf sections into the dataclasses of siglona, strictly.

Every key of a config section must name a field of the dataclass it fills: an unknown key is one
clear error that names its full path (``task.commands.vx_range``), never silently ignored.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Mapping
from typing import Any

try:
    from omegaconf import DictConfig, ListConfig, OmegaConf
except ImportError:  # pragma: no cover
    DictConfig = ListConfig = OmegaConf = None


class ConfigError(ValueError):
    """A config value or key that siglona cannot use."""


# the ``mode`` values of torch.compile that a ``*.compile_mode`` key accepts (None: the default)
TORCH_COMPILE_MODES = (None, "default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


class CompiledOrEager:
    """``fn`` through ``torch.compile(dynamic=False, mode=mode)``; if the compiled function fails
    on its first call (an op or backend this machine's compiler cannot handle), one warning that
    names ``flag`` and the error, then ``fn`` eagerly from there on (``self.compiled`` is None)."""

    def __init__(self, fn, flag: str, what: str, mode: str | None = None):
        import torch

        self.eager, self.flag, self.what = fn, flag, what
        self.compiled = torch.compile(fn, dynamic=False, mode=mode)
        self._ok = False  # set once the compiled function ran

    def __call__(self, *args):
        if self.compiled is None:
            return self.eager(*args)
        if self._ok:
            return self.compiled(*args)
        try:
            out = self.compiled(*args)
        except Exception as err:  # noqa: BLE001 - any compiler failure: say it, then run eagerly
            import warnings

            warnings.warn(f"{self.flag}: the compiled {self.what} failed on its first call "
                          f"({type(err).__name__}: {str(err)[:300]}); continuing with the eager {self.what}")
            self.compiled = None
            return self.eager(*args)
        self._ok = True
        return out


def flatten(d: Mapping, prefix: str = "") -> dict:
    """A nested mapping as one level of dotted keys: ``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def to_container(cfg: Any) -> Any:
    """Plain Python containers from an OmegaConf node (resolved), or the value itself."""
    if OmegaConf is not None and isinstance(cfg, (DictConfig, ListConfig)):
        return OmegaConf.to_container(cfg, resolve=True)
    return cfg


_SCALARS = (bool, int, float, str)


def _scalar_types(ftype) -> tuple | None:
    """The plain types a field annotated ``ftype`` takes (``int``, ``float | None``, ...), or None
    for any other annotation (lists, dicts, dataclasses), which are not checked here."""
    if ftype in _SCALARS:
        return (ftype,)
    if typing.get_origin(ftype) not in (typing.Union, types.UnionType):
        return None
    args = typing.get_args(ftype)
    if args and all(a in _SCALARS or a is type(None) for a in args):
        return args
    return None


def _check_type(value, types: tuple, path: str) -> None:
    if value is None and type(None) in types:
        return
    ok = any(isinstance(value, t) and not (t in (int, float) and isinstance(value, bool)) for t in types)
    ok |= float in types and isinstance(value, int) and not isinstance(value, bool)
    if not ok:
        names = " or ".join("null" if t is type(None) else t.__name__ for t in types)
        raise ConfigError(f"{path} must be {names}, got {value!r}")


_RANGE = re.compile(r"^(ordered )?(?:([\[(])\s*(-?[\d.e+-]+|-inf)\s*,\s*(-?[\d.e+-]+|inf)\s*([\])])|(>=|>)\s*(-?[\d.e+-]+))$")


def check_range(value, spec: str, path: str) -> None:
    """Raise ConfigError unless ``value`` (a number, or each number of a tuple or list) lies in
    ``spec``: ``"> 0"``, ``">= 0"``, ``"[0, 1]"``, ``"(0, 1]"``, ...; ``"ordered ..."`` also asks a
    pair to be (low, high). Non-finite numbers never pass. None passes (an optional value unset)."""
    m = _RANGE.match(spec)
    if m is None:  # pragma: no cover - a programming error in a RANGES table
        raise ValueError(f"bad range spec {spec!r} for {path}")
    ordered, lb, lo, hi, rb, op, bound = m.groups()
    if value is None:
        return
    values = list(value) if isinstance(value, (tuple, list)) else [value]
    for v in values:
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if ok and op is not None:
            ok = v >= float(bound) if op == ">=" else v > float(bound)
        elif ok:
            lo_f, hi_f = float(lo), float(hi)
            ok = (v >= lo_f if lb == "[" else v > lo_f) and (v <= hi_f if rb == "]" else v < hi_f)
        if not ok:
            verb = "be" if op is not None else "lie in"
            raise ConfigError(f"{path} must {verb} {spec.removeprefix('ordered ')}"
                              f"{' (each value)' if len(values) > 1 or isinstance(value, (tuple, list)) else ''}"
                              f", got {value!r}")
    if ordered and (len(values) != 2 or values[0] > values[1]):
        raise ConfigError(f"{path} must be a (low, high) pair with low <= high, got {value!r}")


def from_dict(cls, data: Mapping | None, path: str = ""):
    """Instantiate dataclass ``cls`` from ``data``, recursing into dataclass-typed fields.

    Raises:
        ConfigError: on a key that is not a field of ``cls`` (its path is in the message), a value
            of the wrong plain type (``env.num_envs=abc``), or when the dataclass' own validation
            rejects a value.
    """
    data = to_container(data) or {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path or cls.__name__}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"{path}." if path else ""
        raise ConfigError(
            f"unknown key(s) {', '.join(where + k for k in unknown)}; "
            f"{path or cls.__name__} accepts: {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, value in data.items():
        sub = f"{path}.{name}" if path else name
        ftype = hints.get(name)
        types = _scalar_types(ftype)
        if types is not None:
            _check_type(value, types, sub)
        if dataclasses.is_dataclass(ftype) and isinstance(value, Mapping):
            kwargs[name] = from_dict(ftype, value, sub)
        elif isinstance(value, list) and typing.get_origin(ftype) is tuple:
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    # the ranges of the class's numbers (its RANGES table: field -> spec of check_range)
    for name, spec in getattr(cls, "RANGES", {}).items():
        if name in kwargs:
            check_range(kwargs[name], spec, f"{path}.{name}" if path else name)
    try:
        return cls(**kwargs)
    except (ValueError, KeyError, TypeError) as err:
        if isinstance(err, ConfigError):
            raise
        where = path or cls.__name__
        message = str(err).strip("'\"")
        raise ConfigError(message if message.startswith(where) else f"{where}: {message}") from err


def check_positive(section: Mapping, keys: typing.Iterable[str], path: str):
    """Raise ConfigError unless every key of ``section`` in ``keys`` is a positive number."""
    for key in keys:
        value = section.get(key)
        if value is None or not isinstance(value, (int, float)) or value <= 0:
            raise ConfigError(f"{path}.{key} must be a positive number, got {value!r}")
