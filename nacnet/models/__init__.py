"""Networks. One model per file: :mod:`nacnet.models.nacnet`."""

from nacnet.models.nacnet import NACNet

__all__ = ["NACNet"]
