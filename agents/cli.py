"""Command lines from dataclasses: one ``--option`` per field, its help the field's doc.

Every CLI of the packages (the trainers, the benchmarks) declares its options as a dataclass and
gets its parser here, and a planner setup's ``field=value`` overrides (``--set mppi.horizon=12``)
are read by the same rules (``from_text``), typed from the dataclass fields they name.

A field is documented either by an attribute docstring on the line(s) after it or by a trailing
``# comment`` on its line; ``field_docs`` reads both from the source, so the docs live in one
place. ``option(...)`` adds what a type cannot say: choices, a range, a positional argument.
``command_line`` writes a config back as the call that gives it, and parsing that call gives the
same config again (``tests/test_cli.py``): a shipped record's command reproduces its run.

How a type becomes an option: ``int``, ``float``, ``str``, ``Path`` one word; ``bool`` a word of
``parse_bool``, or the bare flag for true (``--sweep``); ``tuple[X, ...]`` any number of words,
``tuple[X, X]`` exactly two; ``X | None`` as ``X``, ``none`` giving None; a dataclass field one
option per field of it, ``--<field>.<its field>`` (``--network.image-features``).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import io
import math
import re
import shlex
import textwrap
import tokenize
import typing
from dataclasses import fields, is_dataclass, replace
from pathlib import Path

TRUE, FALSE = ("true", "1", "yes"), ("false", "0", "no")
_SCALARS = (int, float, str, Path)


def parse_bool(text: str) -> bool:
    """``true|false|1|0|yes|no`` (any case). ``type=bool`` would make ``--flag false`` true."""
    if text.lower() in TRUE + FALSE:
        return text.lower() in TRUE
    raise argparse.ArgumentTypeError(f"expected one of {', '.join(TRUE + FALSE)}, got {text!r}")


def option(default=dataclasses.MISSING, *, choices=None, low=None, high=None, positional: bool = False,
           metavar=None, nargs=None, extend: bool = False, doc: str | None = None, **kwargs):
    """A dataclass field with what its type cannot say about its option: ``choices``; a range
    ``[low, high]`` (``check_ranges``, each element of a tuple); ``positional`` (no ``--``);
    ``metavar``; ``nargs="+"`` (a tuple of at least one word); ``extend`` (a repeated option adds to
    the tuple instead of replacing it); ``doc`` (help computed at import, instead of the field's
    docstring). No default: a required option."""
    cli = {k: v for k, v in dict(choices=choices, low=low, high=high, positional=positional, metavar=metavar,
                                 nargs=nargs, extend=extend, doc=doc).items() if v is not None and v is not False}
    return dataclasses.field(default=default, metadata={"cli": cli}, **kwargs)


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field: doc}`` for the dataclass ``cls`` and its dataclass bases: ``option(doc=...)``, else the
    attribute docstring after a field, else the trailing comments on its line(s). Undocumented fields
    are absent."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if is_dataclass(klass):
            docs.update(_own_field_docs(klass))
    docs.update({f.name: f.metadata["cli"]["doc"] for f in fields(cls) if "doc" in f.metadata.get("cli", {})})
    return docs


def _own_field_docs(cls: type) -> dict[str, str]:
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):  # no source to read (e.g. defined in a REPL): options without docs
        return {}
    comments = {token.start[0]: token.string.lstrip("#").strip()
                for token in tokenize.generate_tokens(io.StringIO(source).readline) if token.type == tokenize.COMMENT}
    body = ast.parse(source).body[0].body
    docs = {}
    for node, after in zip(body, [*body[1:], None]):
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        if isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str):
            doc = after.value.value
        else:
            doc = " ".join(comments[line] for line in range(node.lineno, node.end_lineno + 1) if line in comments)
        if doc.strip():
            docs[node.target.id] = " ".join(doc.split())  # argparse re-wraps help anyway
    return docs


def _unwrap_optional(hint):
    """``(X, True)`` for ``X | None``, else ``(hint, False)``."""
    args = typing.get_args(hint)
    if type(None) in args and len(args) == 2:
        return next(a for a in args if a is not type(None)), True
    return hint, False


def _none_or(read):
    """``read``, with the word ``none`` (any case) giving None."""
    def none_or(text: str):
        return None if text.lower() == "none" else read(text)
    none_or.__name__ = getattr(read, "__name__", "value")  # argparse names it in "invalid <name> value"
    none_or.__wrapped__ = read
    return none_or


def _word_type(hint):
    """The ``type=`` that reads one word of a field of type ``hint``; None if none does."""
    return parse_bool if hint is bool else hint if hint in _SCALARS else None


def _metavar(hint) -> str:
    return "{true,false}" if hint is bool else hint.__name__.upper()


def _argument_kwargs(cls: type, name: str, hint, cli: dict) -> dict:
    """``add_argument`` keywords that parse the field ``name`` of type ``hint``."""
    hint, optional = _unwrap_optional(hint)
    wrap = _none_or if optional else (lambda read: read)
    kwargs = {"choices": cli.get("choices"), "metavar": cli.get("metavar")}
    if hint is bool:
        kwargs.update(type=wrap(parse_bool), nargs="?", const=True, metavar=kwargs["metavar"] or _metavar(bool))
    elif _word_type(hint):
        kwargs.update(type=wrap(hint), metavar=kwargs["metavar"] or (None if kwargs["choices"] else _metavar(hint)))
    else:
        args = typing.get_args(hint)
        elements = set(args) - {Ellipsis}
        if not (typing.get_origin(hint) is tuple and len(elements) == 1 and _word_type(element := next(iter(elements)))):
            raise TypeError(f"add_config_options: {cls.__name__}.{name} has type {hint}, which has no option; valid "
                            f"types are int, float, str, Path, bool, tuples of one of them, X | None, or a dataclass "
                            f"(its fields); pass skip=({name!r},) to leave it out")
        nargs = cli.get("nargs", "*") if Ellipsis in args else len(args)
        kwargs.update(type=_word_type(element), nargs=nargs, action=_StoreTuple, extend=bool(cli.get("extend")),
                      metavar=kwargs["metavar"] or (None if kwargs["choices"] else _metavar(element)))
    return {k: v for k, v in kwargs.items() if v is not None}


class _StoreTuple(argparse.Action):
    """``nargs`` collects a list; the config's field (and its ``==``) wants a tuple. With ``extend``,
    each use of the option adds to what is there (``--set a=1 --set b=2``)."""

    def __init__(self, *args, extend: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.extend = extend

    def __call__(self, parser, namespace, values, option_string=None):
        before = getattr(namespace, self.dest, None)
        before = tuple(before) if self.extend and isinstance(before, (tuple, list)) else ()
        setattr(namespace, self.dest, before + tuple(values))


def _words(value) -> list[str]:
    """``value`` as the command-line words that parse back to it."""
    if isinstance(value, bool):
        return ["true" if value else "false"]
    if isinstance(value, (tuple, list)):  # (a list: a tuple read back from config.json)
        return [word for item in value for word in _words(item)]
    return ["none"] if value is None else [str(value)]  # str(float) is its repr: exact


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING


def dotted_fields(defaults, skip: tuple[str, ...] = (), prefix: str = ""):
    """``(dotted name, owning class, field, default value)`` of every init field of ``defaults`` (a
    dataclass or an instance), a field holding a dataclass giving those of its own fields instead,
    named ``<field>.<its field>``, recursively; fields named in ``skip`` left out."""
    for f in fields(defaults):
        if not f.init or f.name in skip:
            continue
        value = getattr(defaults, f.name) if not isinstance(defaults, type) else _default(f)
        if is_dataclass(value):
            yield from dotted_fields(value, (), f"{prefix}{f.name}.")
        else:
            yield prefix + f.name, (defaults if isinstance(defaults, type) else type(defaults)), f, value


def _option_name(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def add_config_options(parser: argparse.ArgumentParser, defaults, skip: tuple[str, ...] = ()) -> None:
    """One ``--option`` per field of the dataclass (or instance) ``defaults`` (``_`` becomes ``-``), its
    help the field's doc (``field_docs``) and default; see the module's docstring for the types."""
    for dest, cls, f, value in dotted_fields(defaults, skip):
        cli = f.metadata.get("cli", {})
        doc = field_docs(cls).get(f.name, "")
        if value is not dataclasses.MISSING and value is not None:
            doc = f"{doc} (default: {shlex.join(_words(value)) or 'empty'})".strip()
        kwargs = _argument_kwargs(cls, f.name, typing.get_type_hints(cls)[f.name], cli)
        kwargs["help"] = doc.replace("%", "%%")  # % is argparse's
        if cli.get("positional"):
            kwargs["metavar"] = cli.get("metavar", dest.upper())
            parser.add_argument(dest, **({} if value is dataclasses.MISSING else {"default": value}), **kwargs)
        elif value is dataclasses.MISSING:
            parser.add_argument(_option_name(dest), dest=dest, required=True, **kwargs)
        else:
            parser.add_argument(_option_name(dest), dest=dest, default=value, **kwargs)


def make_parser(cls: type, description: str | None, **parser_kwargs) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with the options of the dataclass ``cls`` (``add_config_options``);
    ``description``: its first line is the parser's."""
    parser = argparse.ArgumentParser(description=(description or "").strip().split("\n\n")[0], **parser_kwargs)
    add_config_options(parser, cls)
    return parser


def check_ranges(parser: argparse.ArgumentParser, cls: type, options) -> None:
    """A usage error naming the option, its range and the value unless every field of ``cls`` with a
    range (``option(low=, high=)``) is in it in ``options`` (a namespace or an instance): an int field
    an integer, a float field a finite number, each element of a tuple."""
    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        cli = f.metadata.get("cli", {})
        if "low" not in cli and "high" not in cli:
            continue
        low, high = cli.get("low", -math.inf), cli.get("high", math.inf)
        value = getattr(options, f.name)
        integer = int in (_unwrap_optional(hints[f.name])[0], *typing.get_args(hints[f.name]))
        for item in value if isinstance(value, tuple) else () if value is None else (value,):
            ok = isinstance(item, int) if integer else isinstance(item, float) and math.isfinite(item)
            if not (ok and low <= item <= high):
                parser.error(f"{_option_name(f.name)} must be {'an integer' if integer else 'a finite number'} "
                             f"in [{low}, {high}], got {item!r}")


def config_from_options(cls: type, options: dict):
    """``cls(**options)`` where the dotted keys of ``add_config_options`` (``network.image_features``)
    become the dataclass fields they name (a ``NetworkConfig`` for ``network``)."""
    flat, nested = {}, {}
    for key, value in options.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[key] = value
    hints = typing.get_type_hints(cls)
    for head, values in nested.items():
        flat[head] = config_from_options(hints[head], values)
    return cls(**flat)


def config_or_usage_error(parser: argparse.ArgumentParser, cls: type, options: dict):
    """``config_from_options(cls, options)``, a bad value (the config's ``ValueError``, e.g.
    ``TrainConfig.gamma must be a finite number in [0, 1], got nan``) a usage error naming its option
    (``--gamma``), before any work starts."""
    try:
        return config_from_options(cls, options)
    except (TypeError, ValueError, ArithmeticError) as error:
        message = re.sub(r"\b[A-Z]\w*Config\.([a-z_.]+[a-z_])\b",
                         lambda m: f"--{m.group(1).replace('_', '-')} ({m.group(0)})", str(error), count=1)
        parser.error(message)


def parse_config(cls: type, argv=None, description: str | None = None, **parser_kwargs):
    """``(options, parser)``: the command line ``argv`` as an instance of ``cls`` (``make_parser``),
    every range (``check_ranges``) and the dataclass's own checks a usage error."""
    parser = make_parser(cls, description, **parser_kwargs)
    args = parser.parse_args(argv)
    check_ranges(parser, cls, args)
    return config_or_usage_error(parser, cls, vars(args)), parser


def value_at(config, dest: str):
    """``config.a.b`` for ``dest`` ``"a.b"`` (a dataclass, or a config.json's nested dicts); KeyError or
    AttributeError if absent."""
    for key in dest.split("."):
        config = config[key] if isinstance(config, dict) else getattr(config, key)
    return config


def command_line(module: str, config: dict, defaults, skip: tuple[str, ...] = ()) -> str:
    """The ``python -m module`` call that gives ``config`` (a dict of the dataclass ``defaults``'
    fields, e.g. a run's config.json): the options of ``add_config_options`` whose value differs
    from the default, as ``--name value`` words quoted for a POSIX shell."""
    words = ["python", "-m", module]
    for dest, _, _, default in dotted_fields(defaults, skip):
        try:
            value = value_at(config, dest)
        except (KeyError, AttributeError):  # a record from before the field existed
            continue
        if _words(value) != _words(default):
            words += [_option_name(dest), *_words(value)]
    return shlex.join(words)


# ------------------------------------------------------------------- one field as one word: field=value

def from_text(hint, text: str, name: str = "value"):
    """``text`` as a value of a field of type ``hint``, written as one word (``field=value``
    overrides): a scalar as an option reads it, an int also as ``1e3``, a tuple's elements
    comma-separated, ``none`` for None where ``X | None``."""
    hint, optional = _unwrap_optional(hint)
    if optional and text.lower() == "none":
        return None
    if typing.get_origin(hint) is tuple:
        element = next(a for a in typing.get_args(hint) if a is not Ellipsis)
        return tuple(from_text(element, word, name) for word in text.replace(" ", ",").split(",") if word)
    if hint is bool:
        if text.lower() not in TRUE + FALSE:
            raise ValueError(f"expected true or false, got {text!r}")
        return text.lower() in TRUE
    if hint is int:
        number = float(text)
        if number != int(number):
            raise ValueError(f"{name} takes an integer, got {text!r}")
        return int(number)
    if hint in _SCALARS:
        return hint(text)
    raise TypeError(f"{name} has type {hint}, which no override sets")


def to_text(value) -> str:
    """A value as ``from_text`` reads it (tuples comma-separated, floats as their repr, None ``none``)."""
    if isinstance(value, (tuple, list)):
        return ",".join(to_text(v) for v in value)
    return _words(value)[0]


def with_text(config, key: str, text: str, what: str, _path: list[str] | None = None):
    """``config`` (a frozen dataclass) with the field at the dotted ``key`` (``mppi.horizon``) read
    from ``text`` (``from_text``, typed by the field), the dataclasses above it replaced. A field that
    is not a setting (``compare=False``: a label) cannot be set. ``ValueError`` naming ``what``
    (``setup``), the key and the valid names for an unknown field, a section or a bad value."""
    path = key.split(".") if _path is None else _path
    names = [f.name for f in fields(config) if f.init and f.compare]
    if path[0] not in names:
        raise ValueError(f"unknown {what} field {key!r}: {type(config).__name__} has {', '.join(names)}")
    current = getattr(config, path[0])
    if is_dataclass(current):
        if len(path) == 1:
            raise ValueError(f"{what} field {key!r} is a section: name one of its fields, e.g. {key}.<field>")
        return replace(config, **{path[0]: with_text(current, key, text, what, path[1:])})
    if len(path) > 1:
        raise ValueError(f"{what} field {path[0]!r} of {key!r} has no fields")
    try:
        return replace(config, **{path[0]: from_text(typing.get_type_hints(type(config))[path[0]], text, path[0])})
    except (TypeError, ValueError) as error:
        raise ValueError(f"{what} override {key}={text}: {error}") from None
