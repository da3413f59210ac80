"""What every command shares: logging set-up, turning input errors into clean exits, the
list grammar, and options made from a config's fields (:func:`config_options`: a knob is
declared once, as a field with its help)."""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import sys
import traceback
import types
import typing
from pathlib import Path

import click

from p2data.errors import P2DataError
from p2data.schema import UNCLOSED

#: Exit code for bad input or usage (1 is "ran, found problems").
EXIT_BAD_INPUT = 2


def setup_logging(verbose: int, quiet: int) -> None:
    """-v: debug, default: info, -q: warnings only, -qq: errors only.

    Counts given to a group and to its subcommand add up (``p2data -q build-pairs ...`` and
    ``p2data build-pairs ... -q`` are the same); a later call replaces the set-up.
    """
    ctx = click.get_current_context(silent=True)
    if ctx is not None:
        root = ctx.find_root()
        counts = root.meta.setdefault("p2data.verbosity", [0, 0])
        if ctx is not root or not ctx.meta.get("p2data.verbosity.seen"):
            counts[0] += verbose
            counts[1] += quiet
            ctx.meta["p2data.verbosity.seen"] = True
        verbose, quiet = counts
    level = logging.INFO - 10 * verbose + 10 * quiet
    logging.basicConfig(
        level=max(logging.DEBUG, min(level, logging.CRITICAL)),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
        force=True,
    )


def verbosity_options(f):
    """Add -v/-q to a command."""
    f = click.option("-q", "--quiet", count=True, help="Less logging (repeatable).")(f)
    f = click.option("-v", "--verbose", count=True, help="More logging (repeatable).")(f)
    return f


def subcommand_verbosity(f):
    """-v/-q on a subcommand too (``p2data build-pairs ... -q``), added to the group's."""

    @functools.wraps(f)
    def wrapper(*args, verbose: int = 0, quiet: int = 0, **kwargs):
        if verbose or quiet:
            setup_logging(verbose, quiet)
        return f(*args, **kwargs)

    return verbosity_options(wrapper)


def split_list(ctx, param, values) -> tuple[str, ...]:
    """The values of a list option: the flag repeated and comma-separated values alike
    (``--scene chess --scene fire`` = ``--scene chess,fire``)."""
    out: list[str] = []
    for v in values or ():
        out += [x.strip() for x in str(v).split(",") if x.strip()]
    return tuple(out)


def list_option(*decls, **kw):
    """An option that takes a list (the CLI's one grammar: repeat the flag, or give several
    values separated by commas; in a command of :class:`ListCommand`, also several values
    after one flag, as an unquoted shell glob expands to)."""
    return click.option(*decls, multiple=True, callback=split_list, **kw)


class ListCommand(click.Command):
    """A command without positional arguments whose list options take several values after
    one flag: ``--shards a.h5 b.h5 c.h5`` (what the shell makes of an unquoted
    ``--shards out/pairs/chess/*.h5``) is read as ``--shards a.h5 --shards b.h5 --shards
    c.h5``. Unambiguous because the command takes no positional argument: a word that
    follows a list option's value and is not an option can only be another value."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        lists, valued = set(), set()
        for p in self.params:
            if isinstance(p, click.Option):
                names = [*p.opts, *p.secondary_opts]
                if p.multiple and not p.is_flag:
                    lists.update(names)
                if not p.is_flag and not p.count:
                    valued.update(p.opts)
        out: list[str] = []
        current = None  # the list option whose values are being read
        i = 0
        while i < len(args):
            a = args[i]
            if a == "--":
                out += args[i:]
                break
            if a.startswith("-") and a != "-":
                name = a.split("=", 1)[0]
                current = name if name in lists else None
                out.append(a)
                if name in valued and "=" not in a and i + 1 < len(args):
                    out.append(args[i + 1])  # the option's own value
                    i += 1
            elif current is not None:
                out += [current, a]  # one more value of the last list option
            else:
                out.append(a)  # click reports it (an unexpected argument)
            i += 1
        return super().parse_args(ctx, out)


def is_clean_error(e: BaseException) -> bool:
    """What a command shows as one line (exit 2): our errors (p2data.errors.P2DataError:
    bad input, a held output lock, an output that could not be written, a lost worker), and
    the operating system's errors on a path (an OSError that names its file: the user's own
    paths: a folder that is not there, a file without permission). Any other exception (a
    ValueError from a broadcast, a zip(strict=True) mismatch, an OSError of ours that names
    no file...) is a bug of ours and keeps its traceback."""
    return isinstance(e, P2DataError) or (isinstance(e, OSError) and e.filename is not None)


def fail_cleanly(f):
    """Report bad input (:func:`is_clean_error`) as one line and exit 2; with ``-v`` the
    traceback is printed first. Everything else propagates with its traceback."""

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        try:
            return f(*args, **kwargs)
        except Exception as e:
            if not is_clean_error(e):
                raise
            if logging.getLogger().isEnabledFor(logging.DEBUG):
                traceback.print_exc(file=sys.stderr)
            click.echo(f"error: {e}", err=True)
            if UNCLOSED:
                # A shard HDF5 could not close (full disk): finalising it at exit would
                # crash the interpreter (SIGSEGV) after this message; leave at once.
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(EXIT_BAD_INPUT)
            sys.exit(EXIT_BAD_INPUT)

    return wrapper


# --- options made from a config's fields ------------------------------------------------


def _dest(key: str) -> str:
    """A click parameter name for a config key (``model.norm`` -> ``model__norm``)."""
    return key.replace(".", "__")


def _key(dest: str) -> str:
    return dest.replace("__", ".")


def _unwrap(hint):
    """The type of a field (``X | None`` -> X)."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 1:
        return args[0]
    return hint


def _click_type(hint, meta: dict):
    if meta.get("choices"):
        return click.Choice([str(c) for c in meta["choices"]])
    t = _unwrap(hint)
    if t is Path:
        return click.Path(path_type=Path)
    return t if t in (int, float, str) else str


def _typed(kind: type, value: str):
    """``value`` as a ``kind`` (a bool from true/false/1/0/yes/no: bool("false") is True)."""
    if kind is bool:
        low = value.strip().lower()
        if low not in ("true", "false", "1", "0", "yes", "no"):
            raise ValueError(value)
        return low in ("true", "1", "yes")
    return kind(value)


def _ints(ctx, param, values) -> tuple[int, ...]:
    out = split_list(ctx, param, values)
    try:
        return tuple(int(v) for v in out)
    except ValueError:
        raise click.BadParameter("give integers, e.g. 1,1,2,4") from None


def _pairs(ctx, param, values) -> tuple[tuple[str, float], ...]:
    out = []
    for v in split_list(ctx, param, values):
        name, sep, w = v.partition("=")
        try:
            out.append((name.strip(), float(w)))
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise click.BadParameter(f"{v!r}: give NAME=NUMBER, e.g. synthetic=2")
    return tuple(out)


def _assign(cls):
    """A callback reading NAME=VALUE values into ((name, value), ...) of ``cls``'s fields."""
    hints = typing.get_type_hints(cls)
    kinds = {f.name: _unwrap(hints[f.name]) for f in dataclasses.fields(cls)}

    def parse(ctx, param, values):
        out = []
        for v in split_list(ctx, param, values):
            name, sep, value = v.partition("=")
            name = name.strip().replace("-", "_")
            if not sep or name not in kinds:
                raise click.BadParameter(f"{v!r}: give NAME=VALUE with NAME one of "
                                         f"{', '.join(kinds)}")
            try:
                out.append((name, _typed(kinds[name], value)))
            except ValueError:
                raise click.BadParameter(
                    f"{v!r}: {name} takes a {kinds[name].__name__}") from None
        return tuple(out)

    return parse


def config_fields(cls, prefix: str = "") -> list[tuple[str, dataclasses.Field, object]]:
    """(key, field, type) of every field of ``cls`` that has a flag, nested configs' fields
    with ``prefix.`` keys, in declaration order."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        form = f.metadata.get("cli", "option")
        if form == "nested":
            out += config_fields(_unwrap(hints[f.name]), f"{prefix}{f.name}.")
        elif form != "derived":
            out.append((prefix + f.name, f, hints[f.name]))
    return out


def derived_fields(cls, prefix: str = "") -> dict[str, str]:
    """key -> where its value comes from, for the fields of ``cls`` without a flag."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        form = f.metadata.get("cli", "option")
        if form == "nested":
            out |= derived_fields(_unwrap(hints[f.name]), f"{prefix}{f.name}.")
        elif form == "derived":
            out[prefix + f.name] = f.metadata.get("help", "")
    return out


def config_options(cls, default_text, skip: tuple[str, ...] = (),
                   required: tuple[str, ...] = ()):
    """Click options for the fields of the config dataclass ``cls`` (nested configs' fields
    too, as ``group.field`` keys), made from their metadata (p2data.fields): the flag, the
    help with ``default_text(key, field)`` after it, the type, the choices. Every option's
    value is None (or empty) unless given, so a preset's value stands; :func:`given` turns
    the command's keyword arguments back into config keys. ``skip``: keys declared by hand
    (options several commands share); ``required``: keys the command cannot run without."""
    decorators = []
    for key, f, hint in config_fields(cls):
        if key in skip:
            continue
        meta, name = f.metadata, key.rsplit(".", 1)[-1]
        form = meta.get("cli", "option")
        flag = meta.get("flag") or "--" + name.replace("_", "-")
        text = meta.get("help", "")
        shown = default_text(key, f)
        helptext = f"{text} {shown}".strip() if shown and "[default" not in text else text
        kw = {"help": helptext}
        if meta.get("metavar"):
            kw["metavar"] = meta["metavar"]
        if form == "list":
            decorators.append(list_option(flag, _dest(key), required=key in required, **kw))
        elif form == "ints":
            decorators.append(click.option(flag, _dest(key), multiple=True, callback=_ints,
                                           **kw))
        elif form == "pairs":
            decorators.append(click.option(flag, _dest(key), multiple=True, callback=_pairs,
                                           **kw))
        elif form == "assign":
            nested = _unwrap(hint)
            fields_help = ", ".join(f"{g.name}={g.default}"
                                    for g in dataclasses.fields(nested))
            kw["help"] = f"{text} [defaults: {fields_help}]"
            decorators.append(click.option(flag, _dest(key), multiple=True,
                                           callback=_assign(nested), **kw))
        elif form == "flag":
            decorators.append(click.option(flag, _dest(key), is_flag=True, default=None,
                                           **kw))
        elif form == "switch":
            decl = flag if "/" in flag else f"{flag}/--no-{flag[2:]}"
            decorators.append(click.option(decl, _dest(key), default=None, **kw))
        else:
            decorators.append(click.option(flag, _dest(key), type=_click_type(hint, meta),
                                           default=None, **kw))

    def apply(fn):
        for d in reversed(decorators):
            fn = d(fn)
        return fn

    return apply


def given(kwargs: dict, cls) -> dict:
    """The config keys of ``cls`` a command's keyword arguments set (None and empty lists
    are "not given": the preset's or the config's value stands); other arguments are left
    out."""
    keys = {_dest(k): k for k, _, _ in config_fields(cls)}
    return {keys[d]: v for d, v in kwargs.items()
            if d in keys and v is not None and v != ()}


def flag_of(cls, key: str) -> str:
    """The flag of a config key (for messages)."""
    for k, f, _ in config_fields(cls):
        if k == key:
            return f.metadata.get("flag") or "--" + k.rsplit(".", 1)[-1].replace("_", "-")
    raise KeyError(key)
