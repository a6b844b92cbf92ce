"""Evaluation (paper: "Experiments"): driving metrics, planners and baselines, the advice benchmark.

* :mod:`gapl.evaluation.metrics`        episode records, success / progress / speed / CR, summaries
* :mod:`gapl.evaluation.planners`       IDM/MOBIL, rollout, greedy, LLM-driven baselines, trained policies
* :mod:`gapl.evaluation.shaped_return`  the shaped return of a run's transforms on evaluation episodes
                                        (``recipes/shaped_return.py``)
* :mod:`gapl.evaluation.advice`         the advice benchmark: effects of the 5 actions against simulator truth
* :mod:`gapl.evaluation.advice_report`  the advice benchmark's report per scenario (``recipes/advice_report.py``)
* :mod:`gapl.evaluation.evaluate`       evaluation runs of any planner (``recipes/evaluate.py``), ``evaluate_planner``
"""
