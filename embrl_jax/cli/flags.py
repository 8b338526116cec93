"""The ``embrl`` flags: one per ``TrainConfig`` setting, and the text form of typed values.

``settings()`` generates one flag per field of ``TrainConfig`` and of its
nested config dataclasses (``--batch-size``, ``--em-hidden``,
``--ppo-num-updates``); ``add_run_flags`` adds them to a subcommand, with the
first sentence of each field's description as help.

Settings travel as text on the command line and as JSON in ``config.json``;
both are converted by the field's type annotation (``int``, ``float``,
``bool``, ``str``, ``tuple[int, ...]``, ``tuple[float, float]``,
``int | None``; the JSON side is ``runs.from_json``):

>>> parse_value("32,32", tuple[int, ...]), parse_value("none", int | None), parse_value("off", bool)
((32, 32), None, False)
>>> format_value((32, 32)), format_value(None), format_value(True)
('32,32', 'none', 'true')
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import types
import typing

# ----------------------------------------------------------------- typed values


def optional_inner(hint):
    """``X`` for ``X | None`` (or ``Optional[X]``), else None."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(hint)) == 2:
            return args[0]
    return None


def tuple_items(hint):
    """``(item_type, None)`` for ``tuple[X, ...]``, ``(None, (X, Y))`` for fixed tuples, else None."""
    if typing.get_origin(hint) is not tuple:
        return None
    args = typing.get_args(hint)
    if len(args) == 2 and args[1] is Ellipsis:
        return args[0], None
    return None, args


def supported(hint) -> bool:
    """Whether ``parse_value`` handles the annotation ``hint``."""
    if hint in (int, float, bool, str):
        return True
    inner = optional_inner(hint)
    if inner is not None:
        return supported(inner)
    items = tuple_items(hint)
    if items is not None:
        each, fixed = items
        return supported(each) if fixed is None else all(supported(h) for h in fixed)
    return False


def parse_value(text: str, hint):
    """Converts command-line text to a value of the annotated type (ValueError if it is not one)."""
    if hint is bool:
        lowered = text.strip().lower()
        if lowered in ("true", "1", "yes", "on"):
            return True
        if lowered in ("false", "0", "no", "off"):
            return False
        raise ValueError(f"expected true or false, got {text!r}")
    if hint is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"expected an int, got {text!r}") from None
    if hint is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"expected a number, got {text!r}") from None
    if hint is str:
        return text
    inner = optional_inner(hint)
    if inner is not None:
        return None if text.strip().lower() == "none" else parse_value(text, inner)
    items = tuple_items(hint)
    if items is not None:
        parts = [p.strip() for p in text.split(",")] if text.strip() else []
        each, fixed = items
        if fixed is None:
            return tuple(parse_value(p, each) for p in parts)
        if len(parts) != len(fixed):
            raise ValueError(f"expected {len(fixed)} comma-separated values, got {text!r}")
        return tuple(parse_value(p, h) for p, h in zip(parts, fixed))
    raise TypeError(f"no text form for values of type {hint!r}")


def format_value(value) -> str:
    """The command-line text of a value (``parse_value``'s inverse)."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return ",".join(format_value(v) for v in value)
    return str(value)


# ---------------------------------------------------------------------- flags


class Setting(typing.NamedTuple):
    """A ``TrainConfig`` field and its flag."""

    path: tuple[str, ...]  # ("batch_size",) or ("em", "hidden")
    flag: str  # --batch-size, --em-hidden
    dest: str  # batch_size, em_hidden
    hint: typing.Any  # the field's type annotation
    default: typing.Any  # its value in TrainConfig()


def settings() -> list[Setting]:
    """One flag per field of ``TrainConfig`` and of its nested config dataclasses, generated from the classes."""
    from embrl_jax.train import TrainConfig

    base, out = TrainConfig(), []
    for field in dataclasses.fields(TrainConfig):
        hint = typing.get_type_hints(TrainConfig)[field.name]
        if not dataclasses.is_dataclass(hint):
            flag = "--" + field.name.replace("_", "-")
            out.append(Setting((field.name,), flag, field.name, hint, getattr(base, field.name)))
            continue
        inner_hints = typing.get_type_hints(hint)
        for inner in dataclasses.fields(hint):
            dest = f"{field.name}_{inner.name}"
            default = getattr(getattr(base, field.name), inner.name)
            flag, hint_ = "--" + dest.replace("_", "-"), inner_hints[inner.name]
            out.append(Setting((field.name, inner.name), flag, dest, hint_, default))
    for s in out:
        if not supported(s.hint):
            raise TypeError(f"TrainConfig setting {'.'.join(s.path)} has a type the command cannot parse: {s.hint}")
    return out


def _field_docs(cls) -> dict[str, str]:
    """First sentence of each field's entry in the class docstring's ``Attributes:`` section.

    The configs document every field there, one entry per field or per list
    of fields (``name: text`` or ``a, b: text``, continued on deeper-indented
    lines); ``tests/cli/test_cli.py`` checks that every flag finds its entry.
    """
    doc = inspect.getdoc(cls) or ""
    docs: dict[str, str] = {}
    current: list[str] = []
    for line in doc.split("Attributes:\n", 1)[1].splitlines() if "Attributes:\n" in doc else []:
        if not line.strip():
            break
        if line.startswith("    ") and current:
            docs.update({name: docs[name] + " " + line.strip() for name in current})
            continue
        names, _, text = line.strip().partition(": ")
        current = names.split(", ")
        docs.update({name: text for name in current})
    return {k: re.split(r"(?<=[\w)\"])[.;] ", v, maxsplit=1)[0].rstrip(".").replace("``", "") for k, v in docs.items()}


def _typed(hint):
    def convert(text):
        try:
            return parse_value(text, hint)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    return convert


def type_name(hint) -> str:
    """A flag's metavar, from the field's annotation.

    >>> type_name(int), type_name(tuple[int, ...]), type_name(tuple[float, float]), type_name(int | None)
    ('INT', 'INT,...', 'FLOAT,FLOAT', 'INT|none')
    """
    inner = optional_inner(hint)
    if inner is not None:
        return f"{type_name(inner)}|none"
    items = tuple_items(hint)
    if items is not None:
        each, fixed = items
        return f"{type_name(each)},..." if fixed is None else ",".join(type_name(h) for h in fixed)
    return getattr(hint, "__name__", str(hint)).upper()


def add_cache_flag(parser) -> None:
    """``--compilation-cache DIR|none`` (``embrl_jax.cli.command.enable_compilation_cache``)."""
    parser.add_argument(
        "--compilation-cache", metavar="DIR",
        help="JAX's persistent compilation cache; 'none' turns it off (default: $EMBRL_JAX_COMPILATION_CACHE, "
        "else $XDG_CACHE_HOME/embrl_jax/jax or ~/.cache/embrl_jax/jax)",
    )  # fmt: skip


def add_run_flags(parser: argparse.ArgumentParser, with_method: bool) -> None:
    """Adds the run flags (task, seeds, checkpoints, devices) and one flag per setting to a subcommand's parser."""
    from embrl_jax.train import TrainConfig

    run = parser.add_argument_group("run")
    run.add_argument("--env", help="task name, see `embrl envs` (default: pendulum)")
    run.add_argument("--env-arg", action="append", metavar="NAME=VALUE", help="set a task constant (repeatable)")
    run.add_argument("--seeds", type=int, help="number of seeds, vmapped and sharded over devices (default: 1)")
    run.add_argument("--seed", type=int, help="base PRNG seed; seed i runs split(key(seed), seeds)[i] (default: 0)")
    run.add_argument("--checkpoint-every", type=int, metavar="K", help="outer steps per jitted chunk (default: 1)")
    run.add_argument("--keep-checkpoints", type=int, metavar="N", help="checkpoints kept, 0: all (default: 3)")
    run.add_argument("--num-devices", type=int, metavar="N", help="shard over the first N devices (default: all)")
    run.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() first (multi-host)")
    add_cache_flag(run)
    nested = {f.name: hint for f in dataclasses.fields(TrainConfig)
              if dataclasses.is_dataclass(hint := typing.get_type_hints(TrainConfig)[f.name])}
    docs = {"": _field_docs(TrainConfig), **{name: _field_docs(cls) for name, cls in nested.items()}}
    groups = {"": parser.add_argument_group("TrainConfig")}
    groups.update({name: parser.add_argument_group(f"{cls.__name__} (--{name}-*)") for name, cls in nested.items()})
    for s in settings():
        if s.path == ("method",) and not with_method:
            continue
        prefix = s.path[0] if len(s.path) == 2 else ""
        text = "set by --method" if s.path == ("em", "estimator") else docs[prefix].get(s.path[-1], s.path[-1])
        flags = [s.flag, "--outer-steps"] if s.path == ("num_outer_steps",) else [s.flag]
        text = f"{text} (default: {format_value(s.default)})".replace("%", "%%")
        # SUPPRESS: a flag left out sets no attribute, so "none" given for an optional setting is told apart.
        groups[prefix].add_argument(*flags, dest=s.dest, type=_typed(s.hint), metavar=type_name(s.hint), help=text,
                                    default=argparse.SUPPRESS)
