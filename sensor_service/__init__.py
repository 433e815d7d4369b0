"""The sensor service: plant + event law, publishing each transmission over Zenoh (``etpo sensor``)."""
