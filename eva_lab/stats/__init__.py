"""Every statistic eva-lab reports, one module per job (docs/architecture.md, "Statistics").

* :mod:`eva_lab.stats.interval` -- the level of every verdict, the confidence check, the :class:`Interval` type.
* :mod:`eva_lab.stats.rates` -- success rates with their Wilson intervals.
* :mod:`eva_lab.stats.paired` -- paired binary comparisons: the exact McNemar test, the paired interval, the verdict.
* :mod:`eva_lab.stats.multiplicity` -- Holm's adjustment of a family of comparisons.
* :mod:`eva_lab.stats.power` -- the exact McNemar test's power, minimum detectable difference and starts needed.
* :mod:`eva_lab.stats.resampling` -- bootstraps over episodes, and over training seeds then starts.
* :mod:`eva_lab.stats.formatting` -- how an interval, a p-value or a verdict is written.

Each module says what it computes by hand and what it takes from SciPy. Every function refuses an
empty sample with a ``ValueError`` (a rate of no episodes is undefined), except
:func:`eva_lab.stats.resampling.episode_means_interval`, which returns None when no episode recorded
a value. Each name is imported from the module that defines it; this package re-exports nothing.
"""
