"""``etpo bench``: every benchmark of the project, on the real transport and offline.

Pure computations (no processes, no sockets):

- :mod:`etpo.benchmarks.cases` -- the paper's examples, their designs and the sampling policies compared;
- :mod:`etpo.benchmarks.budget` -- equal-budget baselines (periodic period, send-on-delta deadband);
- :mod:`etpo.benchmarks.accuracy` -- estimation error and bracket violations of an estimate stream,
  and the zero-order-hold Luenberger baseline;
- :mod:`etpo.benchmarks.stats` -- percentiles, fits and CPU/memory readings;
- :mod:`etpo.benchmarks.pareto` -- offline error-versus-samples sweeps and their plot;
- :mod:`etpo.benchmarks.tables` -- the tables printed and written to ``docs/benchmarks.md``;
- :mod:`etpo.benchmarks.machine` -- what the numbers were measured on;
- :mod:`etpo.benchmarks.soak_checks` -- the verdict of a soak run from the services' summaries.

Offline, in one process (``etpo bench design|simulate|telemetry``):

- :mod:`etpo.benchmarks.design_scaling` -- design time against plant size (LMI, LP);
- :mod:`etpo.benchmarks.simulate_speed` -- wall time of one offline simulation run;
- :mod:`etpo.benchmarks.telemetry_cost` -- what dense Rerun logging costs the caller.

Process orchestration:

- :mod:`etpo.benchmarks.netlab` -- network namespaces joined by veth links (bytes on the wire);
- :mod:`etpo.benchmarks.packets`, :mod:`etpo.benchmarks.latency`, :mod:`etpo.benchmarks.throughput`,
  :mod:`etpo.benchmarks.soak`;
- helper processes: :mod:`etpo.benchmarks.prewarm`, :mod:`etpo.benchmarks.recorder`,
  :mod:`etpo.benchmarks.echo`, :mod:`etpo.benchmarks.loadgen`.
"""
