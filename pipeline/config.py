"""Typed dataclass configs, presets, and the command line generated from them.

A recipe declares its hyper-parameters as a dataclass deriving from :class:`RecipeConfig`,
one :func:`param` per field with its help text, and a dict of presets::

    @dataclass
    class MyConfig(RecipeConfig):
        lr: float = param(1e-3, "Adam learning rate.")

        def validate(self) -> None:
            require(self.lr > 0, f"lr must be > 0, got {self.lr}")

    PRESETS = {"smoke": {"lr": 1e-2}, "default": {}, "paper": {}}
    run = parse_cli(MyConfig, PRESETS, description=__doc__)

``--help`` lists every field with its help, type and default; ``--preset`` picks the base
values, explicit flags override them, and the result is type-checked and validated before any
work starts. A field ``num_frames`` is set with ``--num-frames VALUE``; booleans take
``true``/``false`` so that sweeps can pass every field the same way.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, Literal, TypeVar

from pipeline.errors import InputError

C = TypeVar("C", bound="RecipeConfig")

# numpy, Gymnasium and dm_control take seeds in [0, 2**32); recipes add offsets to the seed
MAX_SEED = 2**31 - 1


class ConfigError(InputError):
    """An invalid or impossible configuration."""


def param(default: Any, help: str) -> Any:
    """A config field with its help text (shown by ``--help``)."""
    if isinstance(default, list | dict | set):
        raise TypeError("mutable defaults are not allowed: use a tuple")
    return dataclasses.field(default=default, metadata={"help": help})


def require(condition: bool, message: str) -> None:
    """Raise :class:`ConfigError` with ``message`` unless ``condition`` holds."""
    if not condition:
        raise ConfigError(message)


@dataclass(frozen=True)
class RecipeConfig:
    """Base of every recipe config: the seed, type checks and validation on construction."""

    seed: int = param(0, "Seed of every random number generator of the run.")

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            _check_type(f.name, getattr(self, f.name), hints[f.name])
        require(0 <= self.seed <= MAX_SEED, f"seed must be in [0, {MAX_SEED}], got {self.seed}")
        self.validate()

    def validate(self) -> None:
        """Check relations between fields; raise :class:`ConfigError` naming the problem."""

    def to_dict(self) -> dict[str, Any]:
        """The config as JSON-ready values (tuples become lists)."""
        return {f.name: _to_json(getattr(self, f.name)) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class Run(Generic[C]):
    """What :func:`parse_cli` returns: the resolved config and how to run it."""

    config: C
    preset: str
    out: Path
    resume: bool
    overwrite: bool
    progress: bool


def apply_preset(cls: type[C], presets: Mapping[str, Mapping[str, Any]], name: str,
                 **overrides: Any) -> C:
    """Build ``cls`` from preset ``name`` updated with ``overrides``; errors name the problem."""
    if name not in presets:
        raise ConfigError(f"unknown preset {name!r}; known presets: {sorted(presets)}")
    values = {**presets[name], **overrides}
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"{cls.__name__} has no field(s) {unknown}; fields: {sorted(known)}")
    return cls(**values)


def parse_cli(cls: type[C], presets: Mapping[str, Mapping[str, Any]],
              argv: Sequence[str] | None = None, *, description: str | None = None,
              default_out: str = "runs/run", resumable: bool = True) -> Run[C]:
    """Parse a recipe's command line into a validated :class:`Run`.

    Invalid values end the program with a usage message (exit code 2) before any work starts.
    A recipe that writes no checkpoint passes ``resumable=False``: it has no ``--resume``.
    """
    parser = build_parser(cls, presets, description=description, default_out=default_out,
                          resumable=resumable)
    args = parser.parse_args(argv)
    overrides = {
        f.name: tuple(value) if isinstance(value, list) else value
        for f in dataclasses.fields(cls)
        if (value := getattr(args, f.name)) is not None
    }
    try:
        config = apply_preset(cls, presets, args.preset, **overrides)
    except (ConfigError, TypeError) as error:
        parser.error(str(error))
    resume = resumable and args.resume
    if resume and args.overwrite:
        parser.error("--resume and --overwrite exclude each other")
    return Run(config=config, preset=args.preset, out=Path(args.out), resume=resume,
               overwrite=args.overwrite, progress=not args.no_progress)


def build_parser(cls: type[RecipeConfig], presets: Mapping[str, Mapping[str, Any]], *,
                 description: str | None = None,
                 default_out: str = "runs/run",
                 resumable: bool = True) -> argparse.ArgumentParser:
    """The argparse parser of a recipe: run options, then one flag per config field.

    ``resumable=False`` leaves out ``--resume`` (a recipe that writes no checkpoint).
    """
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    run = parser.add_argument_group("run")
    run.add_argument("--preset", choices=sorted(presets), default="default",
                     help="base values of the config (fields below override them); "
                          "smoke: a check in under a minute; paper: the thesis's settings")
    run.add_argument("--out", default=default_out,
                     help="output folder: metrics.csv, config.json, plots"
                          + (", checkpoints" if resumable else "") + " (default: %(default)s)")
    if resumable:
        run.add_argument("--resume", action="store_true",
                         help="continue the run in --out from its last checkpoint")
    run.add_argument("--overwrite", action="store_true",
                     help="start over in an --out folder that already holds results")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    fields = parser.add_argument_group(f"config ({cls.__name__})")
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        _add_field(fields, f, hints[f.name], presets)
    return parser


def load_config(cls: type[C], path: str | Path) -> C:
    """Read a ``config.json`` written by :func:`save_config` back into ``cls``."""
    data = json.loads(Path(path).read_text())
    hints = typing.get_type_hints(cls)
    values = {k: _from_json(v, hints[k]) for k, v in data["config"].items() if k in hints}
    return cls(**values)


def save_config(config: RecipeConfig, path: str | Path, *, preset: str, recipe: str,
                machine: Mapping[str, Any] | None = None) -> None:
    """Write the resolved config to ``path`` atomically (a kill never leaves half a file), with
    the ``machine`` it runs on when given (see :func:`pipeline.run_dir.machine_record`)."""
    payload: dict[str, Any] = {"recipe": recipe, "preset": preset, "config": config.to_dict()}
    if machine is not None:
        payload["machine"] = dict(machine)
    write_text_atomic(Path(path), json.dumps(payload, indent=2, sort_keys=True) + "\n")


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path`` and rename it over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def _add_field(group: argparse._ArgumentGroup, f: dataclasses.Field, hint: Any,
               presets: Mapping[str, Mapping[str, Any]]) -> None:
    preset_values = {name: values[f.name] for name, values in presets.items() if f.name in values}
    default_text = f"default: {f.default!r}"
    if preset_values:
        default_text += "; " + ", ".join(f"{k}: {v!r}" for k, v in preset_values.items())
    help_text = f"{f.metadata.get('help', '')} ({default_text})".replace("%", "%%")  # argparse
    kwargs: dict[str, Any] = {"dest": f.name, "default": None, "help": help_text}
    base, optional = _unwrap_optional(hint)
    if typing.get_origin(base) is Literal:
        kwargs["choices"] = typing.get_args(base)
        kwargs["type"] = type(typing.get_args(base)[0])
    elif typing.get_origin(base) is tuple:
        kwargs["nargs"] = "+"
        kwargs["type"] = typing.get_args(base)[0]
        kwargs["metavar"] = typing.get_args(base)[0].__name__.upper()
    elif base is bool:
        kwargs["type"] = _parse_bool
        kwargs["metavar"] = "{true,false}"
    else:
        kwargs["type"] = base
        kwargs["metavar"] = base.__name__.upper()
    if optional:
        kwargs["type"] = _none_or(kwargs["type"])
    names = [f"--{f.name.replace('_', '-')}"]
    if "_" in f.name:
        names.append(f"--{f.name}")
    group.add_argument(*names, **kwargs)


def _unwrap_optional(hint: Any) -> tuple[Any, bool]:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(hint)) == 2:
            return args[0], True
        raise TypeError(f"unsupported config type {hint}: use X | None or a single type")
    return hint, False


def _parse_bool(text: str) -> bool:
    lowered = text.lower()
    if lowered in ("true", "1", "yes"):
        return True
    if lowered in ("false", "0", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _none_or(parse: Any) -> Any:
    def parse_optional(text: str) -> Any:
        return None if text.lower() == "none" else parse(text)

    parse_optional.__name__ = getattr(parse, "__name__", "value")
    return parse_optional


def _check_type(name: str, value: Any, hint: Any) -> None:
    base, optional = _unwrap_optional(hint)
    if value is None:
        if not optional:
            raise ConfigError(f"{name} must not be None")
        return
    origin = typing.get_origin(base)
    if origin is Literal:
        if value not in typing.get_args(base):
            raise ConfigError(f"{name} must be one of {typing.get_args(base)}, got {value!r}")
    elif origin is tuple:
        item = typing.get_args(base)[0]
        if not isinstance(value, tuple) or not all(_is_instance(v, item) for v in value):
            raise ConfigError(f"{name} must be a tuple of {item.__name__}, got {value!r}")
    elif not _is_instance(value, base):
        raise ConfigError(f"{name} must be {base.__name__}, got {value!r}")


def _is_instance(value: Any, cls: type) -> bool:
    if cls is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if cls is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, cls)


def _to_json(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _from_json(value: Any, hint: Any) -> Any:
    base, _ = _unwrap_optional(hint)
    if typing.get_origin(base) is tuple and value is not None:
        return tuple(value)
    if base is float and isinstance(value, int):
        return float(value)
    return value
