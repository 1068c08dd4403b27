"""Evaluation: pose metrics (:mod:`nacnet.eval.metrics`), the classical robust estimators nacnet
is compared with (:mod:`nacnet.eval.baselines`) and the benchmark that runs them
(:mod:`nacnet.eval.benchmark`; its parts by job: ``bench_config``, ``sources``, ``estimators``,
``memory``, ``store``, ``bench_report``; the per-set summaries and tables in ``report``).

Submodules are imported explicitly (``from nacnet.eval import baselines``); importing this
package pulls in nothing heavy.
"""
