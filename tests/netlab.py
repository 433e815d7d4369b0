"""The network-namespace lab of the multi-host tests; it lives in :mod:`etpo.benchmarks.netlab`,
which ``etpo bench packets`` uses as well (one implementation for both)."""

from etpo.benchmarks.netlab import HOSTS, Counters, NetLab, netns_unavailable_reason, remove_stale

__all__ = ["HOSTS", "Counters", "NetLab", "netns_unavailable_reason", "remove_stale"]
