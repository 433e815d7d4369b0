"""Code both etpo services use: models, plant files, designs, wire format, key expressions.

The pure-math modules here (``model``, ``three_tank``, ``event_law``, ``observer``,
``plant_sim``) import no network or telemetry library, so they are tested without one. BLAS
threads are pinned by the parent package (:mod:`etpo`), which Python imports before this one.
"""
