"""Text of the secured Zenoh files: rendering the ``deploy/zenoh`` templates, the user/password dictionary (pure).

The templates carry ``${ETPO_CERTS_DIR}``, ``${ETPO_PLANT}``, ``${ETPO_SENSOR_PASSWORD}`` and
``${ETPO_OBSERVER_PASSWORD}`` inside JSON5 strings; values are escaped as JSON string contents,
so any path renders to a configuration that still parses. A placeholder given several values
(the plants of one credential) renders each line that holds it once per value, in order: the
templates keep such a placeholder to one array element per line (JSON5 allows the trailing
comma), so one plant renders as ``envsubst`` would. The dictionary is the router's
``transport/auth/usrpwd/dictionary_file``: one ``user:password`` line per user.
"""

from __future__ import annotations

import json
import re
import secrets
from collections.abc import Mapping, Sequence

from etpo.shared.errors import InputError

__all__ = ["PLACEHOLDERS", "USERS", "format_usrpwd", "new_password", "parse_usrpwd", "render_template"]

#: The placeholders a template may use.
PLACEHOLDERS = ("ETPO_CERTS_DIR", "ETPO_PLANT", "ETPO_SENSOR_PASSWORD", "ETPO_OBSERVER_PASSWORD")
#: The users of ``router-secure.json5``, in the dictionary's order.
USERS = ("sensor", "observer")
_PLACEHOLDER = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")


def render_template(text: str, values: Mapping[str, str | Sequence[str]], name: str = "template") -> str:
    """``text`` with every ``${NAME}`` replaced by ``values[NAME]`` escaped for a JSON5 string; a line
    holding a placeholder with a sequence of values is repeated once per value (module docstring).

    Raises
    ------
    InputError
        If the template uses a placeholder that ``values`` does not give, or a line holds two
        placeholders with several values (``name`` identifies the template).
    """
    unknown = sorted({m.group(1) for m in _PLACEHOLDER.finditer(text)} - set(values))
    if unknown:
        raise InputError(f"{name} uses unknown placeholder(s) {', '.join('${' + u + '}' for u in unknown)}")
    return "".join(_render_line(line, values, name) for line in text.splitlines(keepends=True))


def _render_line(line: str, values: Mapping[str, str | Sequence[str]], name: str) -> str:
    repeated = sorted(
        {m.group(1) for m in _PLACEHOLDER.finditer(line)} - {k for k, v in values.items() if isinstance(v, str)}
    )
    if len(repeated) > 1:
        raise InputError(f"{name}: one line repeats for both {' and '.join('${' + u + '}' for u in repeated)}")
    if not repeated:
        return _substituted(line, values)
    key = repeated[0]
    return "".join(_substituted(line, {**values, key: v}) for v in values[key])


def _substituted(line: str, values: Mapping[str, str | Sequence[str]]) -> str:
    """``line`` with each placeholder replaced by its (single) value, escaped for a JSON5 string."""
    return _PLACEHOLDER.sub(lambda m: json.dumps(values[m.group(1)])[1:-1], line)


def new_password() -> str:
    """A random password: 32 hex digits (128 bits), safe inside JSON5 and shell quoting."""
    return secrets.token_hex(16)


def parse_usrpwd(text: str) -> dict[str, str]:
    """The ``user:password`` lines of a dictionary (the first line of a user wins; blank lines are skipped)."""
    users: dict[str, str] = {}
    for line in text.splitlines():
        user, sep, password = line.partition(":")
        if sep and user and password:
            users.setdefault(user, password)
    return users


def format_usrpwd(passwords: Mapping[str, str]) -> str:
    """The dictionary text for ``passwords`` (``user -> password``)."""
    for user, password in passwords.items():
        if not user or ":" in user or "\n" in user + password or not password:
            raise InputError(f"user {user!r} cannot be written to a user:password dictionary")
    return "".join(f"{user}:{password}\n" for user, password in passwords.items())
