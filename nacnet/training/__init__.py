"""Training NACNet: config-driven two-stage training with fault-tolerant checkpoints and DDP.

- :func:`train` (:mod:`nacnet.training.trainer`): the loop that ``nacnet train`` runs.
- :mod:`nacnet.data.sources` (re-exported by :mod:`nacnet.training.data`): datasets / loaders
  from the config (mixed sources, transforms); :mod:`nacnet.data.precompute`: precomputed samples.
- :mod:`nacnet.training.validation`: validation metrics (mAP, AUC, inlier F1).
- :mod:`nacnet.training.checkpoint`: atomic checkpoint writes, loading, RNG states.
- :mod:`nacnet.training.resume`: which config changes a resumed run accepts.
- :mod:`nacnet.training.run_log`: ``train.log``, ``metrics.jsonl`` and the run's log lines.
- :mod:`nacnet.training.model_state`: ``train.init_from``, weights snapshots and exports.
- :mod:`nacnet.training.distributed`: DistributedDataParallel helpers (``torchrun``).

The config is :mod:`nacnet.config`; see ``docs/training.md``.
"""

from nacnet.training.trainer import train

__all__ = ["train"]
