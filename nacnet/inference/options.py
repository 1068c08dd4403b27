"""One frozen :class:`InferenceOptions`: every runtime setting of an estimation call, resolved
once (``"auto"`` / None defaults, the ``NACNET_THREADS`` environment variable) by
:meth:`InferenceOptions.resolve`, then passed down unchanged to the core
(:func:`nacnet.inference.estimate_normalized`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from nacnet.inference.protocol import MIN_INLIERS
from nacnet.inference.threads import inference_threads
from nacnet.models.nacnet import check_precision
from nacnet.quality import QUALITY_MIN

__all__ = ["CPU_CHUNK_MATCHES", "MAX_MATCHES", "MIN_MATCHES", "InferenceOptions", "parse_device"]

MIN_MATCHES = 8  # the weighted eight-point solver (paper Eq. 2-3)
MAX_MATCHES = 8192  # matches the network sees per pair (more are subsampled: nacnet.api, "Large N")
CPU_CHUNK_MATCHES = 4096  # CPU: pairs per network call so that B x N stays about this (cache-sized)


def parse_device(device: str | torch.device) -> torch.device:
    """``torch.device(device)``, with a ``ValueError`` naming the argument for a bad name."""
    try:
        return torch.device(device)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(
            f"device: expected e.g. 'cpu', 'cuda' or 'cuda:1', got {device!r} ({str(exc).splitlines()[0][:80]})"
        ) from None


def check_refine(refine: Any, min_quality: Any) -> None:
    """ValueError unless ``refine`` is a bool and ``min_quality`` None or a number in [0, 1]."""
    if not isinstance(refine, (bool, np.bool_)):
        raise ValueError(f"refine: expected True or False, got {refine!r}")
    if min_quality is not None and (
        isinstance(min_quality, bool)
        or not isinstance(min_quality, (int, float, np.floating))
        or not 0.0 <= float(min_quality) <= 1.0
    ):
        raise ValueError(f"min_quality: expected a number in [0, 1] or None, got {min_quality!r}")


def check_options(max_matches: Any, seed: Any, min_inliers: Any) -> None:
    """ValueError unless ``max_matches`` is None or an integer >= :data:`MIN_MATCHES`, ``seed`` a
    non-negative integer below 2**63 and ``min_inliers`` a positive integer."""
    if max_matches is not None and (
        isinstance(max_matches, bool) or not isinstance(max_matches, (int, np.integer)) or max_matches < MIN_MATCHES
    ):
        raise ValueError(f"max_matches: expected an integer >= {MIN_MATCHES} or None, got {max_matches!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    if isinstance(min_inliers, bool) or not isinstance(min_inliers, (int, np.integer)) or min_inliers < 1:
        raise ValueError(f"min_inliers: expected a positive integer, got {min_inliers!r}")


@dataclass(frozen=True)
class InferenceOptions:
    """The settings of one estimation call, already resolved (build with :meth:`resolve`).

    Fields:
        device: where to run; None: the model's device (for the shipped model: CUDA if available).
        precision: the network's precision for the call: None (the model's own setting),
            ``"auto"`` (:func:`nacnet.models.nacnet.resolve_precision`, applied with the model),
            ``"fp32"`` or ``"bf16"``. The pose and every check run in float64 either way.
        compile: ``torch.compile`` the NAC blocks when the model is loaded (:func:`load_model`).
        threads: torch intra-op threads for the call (0: torch's own setting);
            :func:`nacnet.inference.inference_threads` when resolved from None.
        max_matches: the network sees at most this many matches per pair (None: no cap).
        seed: seed of the subsampling of larger pairs.
        min_inliers: fewer predicted inliers (or, with ``checks``, inliers in front of both
            cameras) fail (the lineage's rule, paper Sec. 4.1).
        checks: run the degeneracy checks (:data:`nacnet.inference.checks.CHECKS`); False: the
            lineage's protocol only.
        refine: refine the linear pose (:mod:`nacnet.refine`, beyond the paper).
        min_quality: with ``checks``, poses whose quality is below this fail ("untrusted");
            resolved from None to :data:`nacnet.quality.QUALITY_MIN`.
        cpu_chunk_matches: on a CPU, pairs per network call so that ``B x N`` stays about this.
    """

    device: torch.device | None = None
    precision: str | None = None
    compile: bool = False
    threads: int = 1
    max_matches: int | None = MAX_MATCHES
    seed: int = 0
    min_inliers: int = MIN_INLIERS
    checks: bool = True
    refine: bool = True
    min_quality: float = QUALITY_MIN
    cpu_chunk_matches: int = CPU_CHUNK_MATCHES

    @classmethod
    def resolve(
        cls,
        *,
        device: str | torch.device | None = None,
        precision: str | None = None,
        compile: bool = False,
        threads: int | None = None,
        max_matches: int | None = MAX_MATCHES,
        seed: int = 0,
        min_inliers: int = MIN_INLIERS,
        checks: bool = True,
        refine: bool = True,
        min_quality: float | None = None,
        cpu_chunk_matches: int = CPU_CHUNK_MATCHES,
    ) -> InferenceOptions:
        """Validate the arguments of an entry point and resolve their defaults, once: ``threads``
        None -> :func:`~nacnet.inference.inference_threads` (reads ``NACNET_THREADS``),
        ``min_quality`` None -> :data:`~nacnet.quality.QUALITY_MIN`, ``device`` -> a
        :class:`torch.device`, ``precision`` checked (``"auto"`` is applied with the model).

        Raises:
            ValueError: a bad option (the message names it).
        """
        check_options(max_matches, seed, min_inliers)
        check_refine(refine, min_quality)
        if precision is not None and not (isinstance(precision, str) and precision.lower() == "auto"):
            check_precision(precision, "precision (fp32, bf16 or auto)")
        if threads is None:
            threads = inference_threads()
        elif isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 0:
            raise ValueError(f"threads: expected a number of threads >= 0 (0 = torch's setting), got {threads!r}")
        if isinstance(cpu_chunk_matches, bool) or not isinstance(cpu_chunk_matches, (int, np.integer)):
            raise ValueError(f"cpu_chunk_matches: expected a positive integer, got {cpu_chunk_matches!r}")
        return cls(
            device=None if device is None else parse_device(device),
            precision=precision,
            compile=bool(compile),
            threads=int(threads),
            max_matches=None if max_matches is None else int(max_matches),
            seed=int(seed),
            min_inliers=int(min_inliers),
            checks=bool(checks),
            refine=bool(refine),
            min_quality=QUALITY_MIN if min_quality is None else float(min_quality),
            cpu_chunk_matches=max(1, int(cpu_chunk_matches)),
        )

    def replace(self, **changes: Any) -> InferenceOptions:
        """A copy with ``changes`` (fields as above, already resolved)."""
        return dataclasses.replace(self, **changes)
