"""Deploy configs (Zenoh JSON5), shipped as package data (read with ``etpo.resources``)."""
