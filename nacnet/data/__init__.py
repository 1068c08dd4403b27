"""Data sources for NACNet, all yielding the same sample dict (:mod:`nacnet.data.sample`):

- :class:`SyntheticPairs` (:mod:`nacnet.data.synthetic`): seeded synthetic two-view pairs;
  :func:`generate_batch` / :class:`TorchSyntheticPairs` (:mod:`nacnet.data.synthetic_torch`):
  the same distribution, batched in torch on any device;
- :class:`ImagePairDataset` (:mod:`nacnet.data.image_pairs`): folders of images with a
  SuperGlue-format ``pairs.txt``, SIFT-2000 nearest-neighbour matches (:mod:`nacnet.data.matching`);
- :class:`OANetHDF5Dataset` (:mod:`nacnet.data.oanet_hdf5`): the lineage's dumped HDF5 files;
- :class:`Augment` (:mod:`nacnet.data.augment`): geometry-exact augmentations.
"""

from nacnet.data.augment import Augment
from nacnet.data.image_pairs import ImagePairDataset, PairInfo, list_sets, read_pairs_file
from nacnet.data.matching import extract_features, match_images
from nacnet.data.oanet_hdf5 import OANetHDF5Dataset
from nacnet.data.sample import collate, make_sample, to_device
from nacnet.data.synthetic import SyntheticConfig, SyntheticPairs, generate_pair
from nacnet.data.synthetic_torch import TorchSyntheticPairs, generate_batch

__all__ = [
    "Augment",
    "ImagePairDataset",
    "OANetHDF5Dataset",
    "PairInfo",
    "SyntheticConfig",
    "SyntheticPairs",
    "TorchSyntheticPairs",
    "collate",
    "extract_features",
    "generate_batch",
    "generate_pair",
    "list_sets",
    "make_sample",
    "match_images",
    "read_pairs_file",
    "to_device",
]
