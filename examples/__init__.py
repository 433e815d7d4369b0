"""Example plant files, shipped as package data (read with ``etpo.resources``)."""
