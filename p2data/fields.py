"""How every field of a command's config is declared: once, with its role, its help and its
command-line form, so that a new knob is one field (the CLI's options are made from these;
cli/common.py :func:`config_options`).

The role (the field's metadata "role") decides whether an output is still the one a re-run
would write:

- ``content``: what the command's outputs are made from: stored with them and compared when
  a re-run decides which outputs to keep;
- ``record``: stored with the outputs but not compared (a preset's name, whose values are
  fields too);
- ``run``: how the command runs (paths, workers, overwrite): neither.

The command-line form (metadata "cli"), besides ``help`` (what the flag's help says; the
default is added from the config or its presets) and optionally ``flag`` (the flag's name,
else ``--`` and the field's name with dashes), ``choices`` and ``metavar``:

- ``option`` (the default): one value, of the field's type;
- ``flag``: a boolean set by the flag alone; ``switch``: ``--x/--no-x`` (``flag`` may name
  both forms, ``"--crop-points/--whole-fragment"``);
- ``list``: several values (the flag repeated or comma-separated); ``ints``: the same, as
  integers;
- ``pairs``: ``NAME=NUMBER`` values, repeated (a tuple of pairs);
- ``assign``: ``NAME=VALUE`` values setting the fields of a nested config (its fields'
  types);
- ``derived``: no flag: the value follows from other fields (``help`` says from which);
- ``nested``: a composed config whose fields become flags of their own (``model.x``).

A leaf: p2data.config, p2net's configs and the readers all declare their fields with it.
"""

from __future__ import annotations

from dataclasses import MISSING, field, fields

ROLES = ("content", "record", "run")
#: The command-line forms of a field (see the module docstring).
CLI_FORMS = ("option", "flag", "switch", "list", "ints", "pairs", "assign", "derived",
             "nested")


def _field(role: str, default, help: str, cli: str, flag: str | None, choices, metavar,
           extra: dict | None = None, **kw):
    if cli not in CLI_FORMS:
        raise ValueError(f"cli must be one of {', '.join(CLI_FORMS)}, got {cli!r}")
    meta = {"role": role, "help": help, "cli": cli, **(extra or {})}
    for k, v in (("flag", flag), ("choices", choices), ("metavar", metavar)):
        if v is not None:
            meta[k] = tuple(v) if k == "choices" else v
    return field(default=default, metadata=meta, **kw)


def content_field(default=MISSING, *, help: str = "", cli: str = "option",
                  flag: str | None = None, choices=None, metavar: str | None = None,
                  stored_if_set: bool = False, **kw):
    """A config field that makes the outputs (see :data:`ROLES`). ``stored_if_set``: a
    field added after outputs were made, stored and compared only when it is not its
    default (which computes what those outputs were made with), so they stay valid and
    their bytes what they were (:func:`stored_values`)."""
    return _field("content", default, help, cli, flag, choices, metavar,
                  {"stored_if_set": True} if stored_if_set else None, **kw)


def stored_values(obj, names: tuple[str, ...]) -> dict:
    """``{name: value}`` of ``obj``'s fields ``names`` but the ``stored_if_set`` fields at
    their default."""
    out = {}
    for f in fields(obj):
        if f.name not in names:
            continue
        value = getattr(obj, f.name)
        if f.metadata.get("stored_if_set") and value == f.default:
            continue
        out[f.name] = value
    return out


def record_field(default=MISSING, *, help: str = "", cli: str = "option",
                 flag: str | None = None, choices=None, metavar: str | None = None, **kw):
    """A config field stored with the outputs but not compared (see :data:`ROLES`)."""
    return _field("record", default, help, cli, flag, choices, metavar, **kw)


def run_field(default=MISSING, *, help: str = "", cli: str = "option",
              flag: str | None = None, choices=None, metavar: str | None = None, **kw):
    """A config field of how the command runs (see :data:`ROLES`)."""
    return _field("run", default, help, cli, flag, choices, metavar, **kw)


def names_with(cls, *roles: str) -> tuple[str, ...]:
    """The fields of ``cls`` with one of ``roles``, in declaration order."""
    return tuple(f.name for f in fields(cls) if f.metadata.get("role") in roles)
