"""Data sources for NACNet: the shared sample dict, synthetic pairs, image-pair folders,
OANet-layout HDF5 files. See :mod:`nacnet.data.sample` for the sample dict."""

from nacnet.data.sample import collate, make_sample, to_device
from nacnet.data.synthetic import SyntheticConfig, SyntheticPairs, generate_pair

__all__ = ["collate", "make_sample", "to_device", "SyntheticConfig", "SyntheticPairs", "generate_pair"]
