"""Text of the secured Zenoh files: rendering the ``deploy/zenoh`` templates, the user/password dictionary (pure).

The templates carry ``${ETPO_CERTS_DIR}``, ``${ETPO_PLANT}``, ``${ETPO_SENSOR_PASSWORD}`` and
``${ETPO_OBSERVER_PASSWORD}`` inside JSON5 strings; values are escaped as JSON string contents,
so any path renders to a configuration that still parses. The dictionary is the router's
``transport/auth/usrpwd/dictionary_file``: one ``user:password`` line per user.
"""

from __future__ import annotations

import json
import re
import secrets
from collections.abc import Mapping

from etpo.shared.errors import InputError

__all__ = ["PLACEHOLDERS", "USERS", "format_usrpwd", "new_password", "parse_usrpwd", "render_template"]

#: The placeholders a template may use.
PLACEHOLDERS = ("ETPO_CERTS_DIR", "ETPO_PLANT", "ETPO_SENSOR_PASSWORD", "ETPO_OBSERVER_PASSWORD")
#: The users of ``router-secure.json5``, in the dictionary's order.
USERS = ("sensor", "observer")
_PLACEHOLDER = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")


def render_template(text: str, values: Mapping[str, str], name: str = "template") -> str:
    """``text`` with every ``${NAME}`` replaced by ``values[NAME]`` escaped for a JSON5 string.

    Raises
    ------
    InputError
        If the template uses a placeholder that ``values`` does not give (``name`` identifies it).
    """
    unknown = sorted({m.group(1) for m in _PLACEHOLDER.finditer(text)} - set(values))
    if unknown:
        raise InputError(f"{name} uses unknown placeholder(s) {', '.join('${' + u + '}' for u in unknown)}")
    return _PLACEHOLDER.sub(lambda m: json.dumps(values[m.group(1)])[1:-1], text)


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
