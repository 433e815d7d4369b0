"""Test-wide settings."""

# Pins BLAS threads (etpo/__init__.py, the one place) before any test module loads numpy.
import etpo  # noqa: F401
