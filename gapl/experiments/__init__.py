"""Experiments (paper: Tables 1-3, Fig. 3, Appendix F): statistics and learning curves.

* :mod:`gapl.experiments.tables`  aggregates over seeds, confidence intervals, tests
* :mod:`gapl.experiments.curves`  learning curves: evaluation points during training, bands, plots
"""
