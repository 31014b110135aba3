"""Command-line flags derived from config dataclass fields: each setting is declared once.

A setting lives in its dataclass (``EvolutionConfig.popsize`` with its type, default and
docstring); :func:`flags_of` turns fields into :class:`Flag` records, :func:`add_flags` declares
them on a parser (type from the annotation, help from the field's docstring, default ``None`` =
"keep the preset's value"), :func:`given` reads back what the user set, and :func:`to_argv`
forwards it to a child process (``dualm up`` -> ``dualm coordinator``) without re-declaring.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import typing
from dataclasses import dataclass
from functools import cache
from typing import Any

from dualm.common.config import ACTION_SPACES, BASE_GAITS, PolicyConfig


@dataclass(frozen=True)
class Flag:
    """One command-line flag for one dataclass field."""

    section: str
    """Which config the value goes to (``evolution``, ``policy``, ``run``)."""
    name: str
    """The dataclass field."""
    flag: str
    """The option string, ``--popsize``."""
    type: Any
    choices: tuple[Any, ...] | None
    help: str

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


def on_off(text: str) -> bool:
    """``on``/``off`` (also true/false, yes/no, 1/0) for boolean fields."""
    value = text.strip().lower()
    if value in ("on", "true", "yes", "1"):
        return True
    if value in ("off", "false", "no", "0"):
        return False
    raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The first sentence-line of each field's docstring (the string literal under it)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs: dict[str, str] = {}
    for field, doc in zip(body, body[1:], strict=False):
        if (isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name)
                and isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant)
                and isinstance(doc.value.value, str)):
            docs[field.target.id] = " ".join(doc.value.value.replace("``", "").split())
    return docs


def flags_of(cls: type, section: str, names: tuple[str, ...], *,
             choices: dict[str, tuple[Any, ...]] | None = None,
             rename: dict[str, str] | None = None) -> tuple[Flag, ...]:
    """Flags for ``names`` of dataclass ``cls``; ``rename`` maps a field to another flag name."""
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    docs = field_docs(cls)
    out = []
    for name in names:
        if name not in known:
            raise ValueError(f"{cls.__name__} has no field {name!r}")
        typ = _scalar(hints[name])
        flag = "--" + (rename or {}).get(name, name).replace("_", "-")
        out.append(Flag(section, name, flag, on_off if typ is bool else typ,
                        (choices or {}).get(name), docs.get(name, "")))
    return tuple(out)


def _scalar(hint: Any) -> Any:
    """int / float / str / bool from a hint, ``X | None`` included."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    typ = args[0] if args else hint
    if typ not in (int, float, str, bool):
        raise TypeError(f"no command-line type for {hint!r}")
    return typ


def add_flags(parser: argparse.ArgumentParser, flags: tuple[Flag, ...]) -> None:
    for f in flags:
        metavar = "on|off" if f.type is on_off else None
        parser.add_argument(f.flag, type=f.type, choices=f.choices, default=None, metavar=metavar,
                            help=f"{f.help} (default: the preset's {f.section}.{f.name})"
                            if f.section != "run" else f.help)


def given(args: argparse.Namespace, flags: tuple[Flag, ...]) -> dict[str, dict[str, Any]]:
    """{section: {field: value}} of the flags the user set (None = not given)."""
    out: dict[str, dict[str, Any]] = {}
    for f in flags:
        value = getattr(args, f.dest)
        if value is not None:
            out.setdefault(f.section, {})[f.name] = value
    return out


def to_argv(args: argparse.Namespace, flags: tuple[Flag, ...]) -> list[str]:
    """The flags the user set, as arguments for another ``dualm`` command that declares them."""
    argv: list[str] = []
    for f in flags:
        value = getattr(args, f.dest)
        if value is not None:
            argv += [f.flag, ("on" if value else "off") if f.type is on_off else str(value)]
    return argv


POLICY_FLAGS = flags_of(PolicyConfig, "policy", ("kind", "hidden", "standardise_inputs", "base_gait",
                                                  "lidar", "skip", "action_repeat",
                                                  "expert_gate", "clock_period", "symmetric",
                                                  "action_space"),
                        choices={"kind": ("dualm", "so"), "base_gait": BASE_GAITS,
                                 "action_space": ACTION_SPACES},
                        rename={"kind": "policy", "hidden": "policy_hidden", "skip": "policy_skip",
                                "symmetric": "policy_symmetric"})
"""The evolved network's flags: ``dualm coordinator``/``up``'s, and those of ``dualm evaluate
--params`` and ``dualm collect-policy`` (the policy a bare vector or a run evolved)."""
