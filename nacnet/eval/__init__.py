"""Evaluation: pose metrics (:mod:`nacnet.eval.metrics`), the classical robust estimators nacnet
is compared with (:mod:`nacnet.eval.baselines`) and the benchmark that runs them.

Submodules are imported explicitly (``from nacnet.eval import baselines``); importing this
package pulls in nothing heavy.
"""
