"""``etpo bench``: packet, latency and throughput benchmarks on the real transport.

Pure computations (no processes, no sockets):

- :mod:`etpo.benchmarks.cases` -- the paper's examples, their designs and the sampling policies compared;
- :mod:`etpo.benchmarks.budget` -- equal-budget baselines (periodic period, send-on-delta deadband);
- :mod:`etpo.benchmarks.accuracy` -- estimation error and bracket violations of an estimate stream,
  and the zero-order-hold Luenberger baseline;
- :mod:`etpo.benchmarks.stats` -- percentiles, fits and CPU/memory readings;
- :mod:`etpo.benchmarks.pareto` -- offline error-versus-samples sweeps and their plot;
- :mod:`etpo.benchmarks.tables` -- the tables printed and written to ``docs/benchmarks.md``;
- :mod:`etpo.benchmarks.machine` -- what the numbers were measured on.

Process orchestration:

- :mod:`etpo.benchmarks.netlab` -- network namespaces joined by veth links (bytes on the wire);
- :mod:`etpo.benchmarks.packets`, :mod:`etpo.benchmarks.latency`, :mod:`etpo.benchmarks.throughput`;
- helper processes: :mod:`etpo.benchmarks.prewarm`, :mod:`etpo.benchmarks.recorder`,
  :mod:`etpo.benchmarks.echo`, :mod:`etpo.benchmarks.loadgen`.
"""
