"""Reading saved sweeps for people: figures (``ecjax plot``, :mod:`ecjax.report.figures`), static HTML
reports (``ecjax report``, :mod:`ecjax.report.html`) and the other report commands of this package.
Statistics across seeds and tasks (IQM, probability of improvement, performance profiles with
stratified bootstrap CIs, via rliable): :mod:`ecjax.report.stats`, and ``ecjax compare``
(:mod:`ecjax.report.compare`).

Nothing is imported eagerly: matplotlib loads on first use.
"""
