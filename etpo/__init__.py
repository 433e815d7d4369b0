"""etpo: event-triggered positive observers as networked services.

The command line lives in :mod:`etpo.cli`; the math and the services in the packages
``shared``, ``design_tool``, ``sensor_service`` and ``observer_service``.
"""

__version__ = "0.1.0"
