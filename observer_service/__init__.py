"""The observer service: subscribes to samples, runs the bracket observer, publishes estimates (``etpo observer``)."""
