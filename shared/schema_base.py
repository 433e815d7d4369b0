"""What every etpo file schema shares: strict tables, documented keys, and one-line errors.

A table is a pydantic model that refuses unknown keys (``extra="forbid"``) and coerces nothing
(``strict``: ``"1.5"`` is not a number). :func:`validate_document` turns pydantic's multi-line
``ValidationError`` into ONE :class:`~etpo.shared.errors.InputError` line that names the path
(``scenario.x0``) and, for a misspelt key, suggests the nearest valid one. :func:`key` declares a
key with its unit, default and example, which :func:`markdown_table` renders for the docs.
"""

from __future__ import annotations

import difflib
import types
import typing
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, JsonValue, ValidationError

from etpo.shared.errors import InputError

__all__ = [
    "FiniteFloat",
    "NonNegFloat",
    "StrictTable",
    "key",
    "markdown_table",
    "nearest_key",
    "one_line",
    "validate_document",
    "with_path",
]

#: A finite number (a TOML integer is accepted, text and booleans are not).
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
#: A finite number ``>= 0``.
NonNegFloat = Annotated[float, Field(allow_inf_nan=False, ge=0)]

Table = TypeVar("Table", bound=BaseModel)


class StrictTable(BaseModel):
    """Base of every file table: unknown keys are errors, values are not coerced."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


def key(
    description: str,
    *,
    unit: str = "",
    default: Any = ...,
    default_text: str | None = None,
    example: str | None = None,
    type_text: str | None = None,
    **constraints: Any,
) -> Any:
    """A documented key: ``Field`` plus the unit, the default as prose and an example for the docs.

    Parameters
    ----------
    description : str
        What the key means (one sentence).
    unit : str
        Physical unit, empty for dimensionless values.
    default : object
        The parsed default (``...``: the key is required).
    default_text : str, optional
        The default as the docs should state it (for defaults computed from other keys).
    example : str, optional
        A TOML line showing the key in use.
    type_text : str, optional
        The type as the docs should state it (for keys whose checks run elsewhere, such as matrices).
    **constraints
        Passed to :func:`pydantic.Field` (``gt``, ``ge``, ``min_length`` ...).
    """
    extra: dict[str, JsonValue] = {
        "unit": unit,
        "default_text": default_text,
        "example": example,
        "type_text": type_text,
    }
    return Field(default, description=description, json_schema_extra=extra, **constraints)


def nearest_key(given: str, valid: list[str]) -> str | None:
    """The valid key ``given`` most likely meant: a case-insensitive match first, else difflib's closest."""
    for v in valid:
        if v.lower() == given.lower():
            return v
    lowered = {v.lower(): v for v in valid}
    close = difflib.get_close_matches(given.lower(), list(lowered), n=1, cutoff=0.6)
    return lowered[close[0]] if close else None


def validate_document(model: type[Table], raw: Any, source: str = "", *, at: tuple[str, ...] = ()) -> Table:
    """``model.model_validate(raw)``, or one :class:`InputError` line ``"<source>: <path> ..."``.

    ``at`` is where ``raw`` sits in its file (``("event_law",)``): it prefixes every path shown.
    """
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        line = one_line(exc, model, at)
        raise InputError(f"{source}: {line}" if source else line) from None


def one_line(exc: ValidationError, model: type[BaseModel], at: tuple[str, ...] = ()) -> str:
    """The first error of ``exc`` as one sentence naming its path (the others follow from fixing it)."""
    errors = exc.errors(include_url=False)
    # A misspelt key also makes the key it stands for "missing": report the misspelling.
    err = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
    loc = tuple(err["loc"])
    kind = err["type"]
    value = err.get("input")
    ctx = err.get("ctx") or {}
    keys = [p for p in loc if isinstance(p, str)]
    path = _dotted((*at, *loc))
    if kind == "extra_forbidden":
        valid = sorted(_fields_at(model, keys[:-1]))
        guess = nearest_key(keys[-1], valid)
        hint = f"did you mean {guess!r}?" if guess else "valid keys: " + ", ".join(valid)
        return f"unknown key {path!r} ({hint})"
    if kind == "missing":
        return f"no [{path}] table" if _is_table(model, keys) else f"{path} is missing (required)"
    if kind in ("value_error", "assertion_error") and "error" in ctx:
        return with_path(str(ctx["error"]), loc, model, at)
    if kind == "literal_error":
        return f"unknown {path} {value!r} (use {ctx.get('expected')})"
    if kind == "finite_number":
        return f"{path} must be a finite number, got {value!r}"
    bounds = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}
    if kind in bounds:
        limit = next(iter(ctx.values()))
        if kind == "greater_than_equal" and limit == 0:
            return f"{path} must be non-negative, got {value!r}"
        if kind == "greater_than" and limit == 0:
            return f"{path} must be a positive number, got {value!r}"
        return f"{path} must be {bounds[kind]} {limit:g}, got {value!r}"
    if kind in _TYPE_WORDS:
        return f"{path} must be {_TYPE_WORDS[kind]}, got {value!r}"
    if kind in ("too_short", "too_long"):
        return f"{path} must have {_length_words(ctx)}, got {ctx.get('actual_length')}"
    return f"{path}: {err['msg']}"


_TYPE_WORDS = {
    "float_type": "a number",
    "float_parsing": "a number",
    "int_type": "an integer",
    "string_type": "text (a quoted string)",
    "bool_type": "true or false",
    "list_type": "a list",
    "dict_type": "a table",
    "model_type": "a table",
    "model_attributes_type": "a table",
}


def _length_words(ctx: dict[str, Any]) -> str:
    if "min_length" in ctx and "max_length" in ctx and ctx["min_length"] == ctx["max_length"]:
        return f"{ctx['min_length']} entries"
    if "min_length" in ctx:
        return f"at least {ctx['min_length']} entries"
    return f"at most {ctx['max_length']} entries"


def _dotted(loc: tuple[Any, ...]) -> str:
    """``("scenario", "x0", 1)`` -> ``"scenario.x0[1]"``: the path a user can find in the file."""
    out = ""
    for p in loc:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "the file"


def with_path(message: str, loc: tuple[Any, ...], model: type[BaseModel], at: tuple[str, ...] = ()) -> str:
    """Put the table path in front of a message from a domain check (``"alpha must be > 0"``).

    A message that starts with the key at ``loc`` or a key of the table at ``loc`` gets the dotted
    prefix (``event_law.alpha must be > 0``); one that already names the full path stays as it is.
    """
    keys = [p for p in loc if isinstance(p, str)]
    shown = [*at, *keys]
    path = ".".join(shown)
    first = message.split(" ", 1)[0].split("[", 1)[0]
    if path and (message.startswith(path + ".") or message.startswith(path + " ")):
        return message
    if shown and first == shown[-1]:
        return ".".join([*shown[:-1], message])
    if first in _fields_at(model, keys):
        return f"{path}.{message}" if path else message
    return f"{path}: {message}" if path else message


def _table_type(annotation: Any) -> type[BaseModel] | None:
    """The model class inside ``annotation`` (``Model``, ``Model | None``, ``Annotated[Model, ...]``)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    origin = typing.get_origin(annotation)
    if origin is Annotated:
        return _table_type(typing.get_args(annotation)[0])
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(annotation):
            found = _table_type(arg)
            if found is not None:
                return found
    return None


def _model_at(model: type[BaseModel], keys: list[str]) -> type[BaseModel] | None:
    current: type[BaseModel] | None = model
    for k in keys:
        if current is None or k not in current.model_fields:
            return None
        current = _table_type(current.model_fields[k].annotation)
    return current


def _fields_at(model: type[BaseModel], keys: list[str]) -> list[str]:
    found = _model_at(model, keys)
    return list(found.model_fields) if found is not None else []


def _is_table(model: type[BaseModel], keys: list[str]) -> bool:
    return bool(keys) and _model_at(model, keys) is not None


def _type_words(annotation: Any) -> str:
    """A short, human name for a key's type in the docs."""
    table = _table_type(annotation)
    if table is not None:
        return "table"
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is Annotated:
        return _type_words(args[0])
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_words(a) for a in args if a is not type(None))
    if origin is Literal:
        return " or ".join(f'`"{a}"`' for a in args)
    if origin is list:
        inner = _type_words(args[0]) if args else "value"
        return f"list of {inner.replace('list', 'rows', 1)}" if inner.startswith("list") else f"list of {inner}s"
    if origin is dict:
        return "table"
    return {float: "number", int: "integer", str: "text", bool: "boolean"}.get(annotation, str(annotation))


def markdown_table(model: type[BaseModel]) -> str:
    """One Markdown table row per key of ``model``: key, type, unit, default, meaning, example."""
    rows = ["| key | type | unit | default | meaning | example |", "|---|---|---|---|---|---|"]
    for name, info in model.model_fields.items():
        extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
        if extra.get("default_text"):
            default = str(extra["default_text"])
        elif info.is_required():
            default = "required"
        elif info.default is None:
            default = "none"
        else:
            default = f"`{info.default!r}`".replace("'", '"')
        example = f"`{extra['example']}`" if extra.get("example") else ""
        unit = str(extra.get("unit") or "")
        kind = str(extra.get("type_text") or _type_words(info.annotation))
        cells = [f"`{name}`", kind, unit, default, info.description or "", example]
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(rows)
