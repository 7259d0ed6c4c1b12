"""Command lines built from the config dataclasses, so each setting is written once: its
field (type, default, help) is its option.

    @dataclass(frozen=True)
    class AdaptConfig:
        lr: float = setting(5e-4, "Adam learning rate of the student")

    p = argparse.ArgumentParser()
    add_config_arguments(p, AdaptConfig)        # --lr 0.0005 ...
    cfg = config_from_args(AdaptConfig, p.parse_args(argv))

Rules: a field `batch_size` is `--batch-size`; an int / float / str field takes one value
(`inf` is a float); a `tuple[T, T]` field takes that many values, a `tuple[T, ...]` one or
more; a bool is a `--name / --no-name` pair (`flag=` renames it: `use_abm` is `--abm`);
`choices=` limits a value; a nested config dataclass gives its fields under a prefix
(`prefix="aug"`: `--aug-zoom 0.85 1.2`). Options a command adds itself (`--resume`) stay
with the command.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

T = TypeVar("T")


def setting(default: Any = dataclasses.MISSING, help: str = "", *, choices: Iterable | None = None,
            flag: str | None = None, prefix: str | None = None, default_factory: Any = dataclasses.MISSING) -> Any:
    """A config field with what its command-line option needs: help, choices, the flag's
    name (without dashes) where it is not the field's, the prefix of a nested config."""
    meta = {"help": help, "choices": None if choices is None else tuple(choices), "flag": flag, "prefix": prefix}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _flag(f: dataclasses.Field) -> str:
    return f.metadata.get("flag") or f.name.replace("_", "-")


def _options(cls: type, skip: Iterable[str], prefix: str = "") -> list[tuple[str, dataclasses.Field, Any, str]]:
    """(dest, field, resolved type, flag) for every field of `cls`, nested configs flattened."""
    hints = typing.get_type_hints(cls)
    rows = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            sub = f.metadata.get("prefix") or f.name
            rows += [(f"{sub}_{d}", g, k, f"{sub}-{fl}") for d, g, k, fl in _options(kind, ())]
        else:
            rows.append((f.name, f, kind, _flag(f)))
    return rows


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def add_config_arguments(parser: argparse.ArgumentParser, cls: type, *, skip: Iterable[str] = (),
                         defaults: Mapping[str, Any] | None = None) -> None:
    """One option per field of the config dataclass `cls` (see the module docstring), less
    `skip`; `defaults` overrides a field's default for this command (e.g. experiments' one
    epoch). Nested fields are named `<prefix>_<field>` in `defaults` and the namespace."""
    defaults = dict(defaults or {})
    for dest, f, kind, flag in _options(cls, tuple(skip)):
        default = defaults.pop(dest, _default(f))
        help_ = f.metadata.get("help", "")
        kw: dict[str, Any] = {"dest": dest, "default": default}
        origin, args = typing.get_origin(kind), typing.get_args(kind)
        if kind is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif origin is tuple:
            kw["type"] = args[0]
            kw["nargs"] = "+" if len(args) == 2 and args[1] is Ellipsis else len(args)
        elif kind in (int, float, str):
            kw["type"] = kind
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: no command-line form for {kind!r}")
        if f.metadata.get("choices"):
            kw["choices"] = f.metadata["choices"]
        kw["help"] = (help_ + " " if help_ else "") + "(default: %(default)s)"
        parser.add_argument(f"--{flag}", **kw)
    if defaults:
        raise TypeError(f"{cls.__name__} has no option for {sorted(defaults)}")


def config_from_args(cls: type[T], args: argparse.Namespace, *, skip: Iterable[str] = (), **overrides: Any) -> T:
    """The config `cls` from a namespace `add_config_arguments` filled (lists back to
    tuples, nested configs rebuilt); `skip`: the fields it was told to skip, which keep
    their defaults (the command's own options of the same name are not read), unless
    `overrides` gives them."""
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    skip = set(skip)
    for f in dataclasses.fields(cls):
        if f.name in overrides:
            values[f.name] = overrides[f.name]
            continue
        if f.name in skip:
            continue
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            sub = f.metadata.get("prefix") or f.name
            inner = {g.name: getattr(args, f"{sub}_{g.name}") for g in dataclasses.fields(kind)
                     if hasattr(args, f"{sub}_{g.name}")}
            values[f.name] = config_from_args(kind, argparse.Namespace(**inner), **{
                g.name: _default(g) for g in dataclasses.fields(kind) if g.name not in inner})
        elif hasattr(args, f.name):
            v = getattr(args, f.name)
            values[f.name] = tuple(v) if typing.get_origin(kind) is tuple else v
    return cls(**values)


def parse_resumable(cls: type[T], prog: str, description: str, argv: list[str] | None = None) -> tuple[T, bool]:
    """A training command's line (pretrain, adapt, distill): the config of `cls` and `--resume`
    (continue from <out>/last.pt), as (config, resume)."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    add_config_arguments(p, cls)
    p.add_argument("--resume", action="store_true", help="continue from <out>/last.pt")
    a = p.parse_args(argv)
    return config_from_args(cls, a), a.resume
