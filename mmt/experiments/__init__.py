"""Latency experiments: MMT against direct and passivity-controlled teleoperation.

* :mod:`mmt.experiments.trial` - one trial in virtual time (:func:`run_trial`).
* :mod:`mmt.experiments.sweep` - sweeps over RTT x mode x trial, local pool or Dask.
* :mod:`mmt.experiments.report` - results.csv, PNG plots and report.md.
* :mod:`mmt.experiments.cli` - ``mmt experiment latency``.
"""
