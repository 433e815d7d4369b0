"""Error types that the command line turns into one clear line and exit code 2."""

from __future__ import annotations

__all__ = ["DesignError", "EtpoError", "InputError", "ModelError"]


class EtpoError(Exception):
    """Base class for every error etpo reports to a user as a single line."""

    exit_code: int = 2


class InputError(EtpoError, ValueError):
    """A file, flag or value given by the user is missing or malformed."""


class ModelError(InputError):
    """A plant model fails validation (shape, finiteness, positivity)."""


class DesignError(InputError):
    """A design cannot be produced or a design file is inconsistent."""
