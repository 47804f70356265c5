"""Streaming loader: MCAP shards of one or more datasets to training batches.

``ShardStream`` (a PyTorch ``IterableDataset`` of batches) and ``StreamLoader`` (the
``DataLoader`` around it that keeps the resumable state) are the whole interface; see
docs/loader.md.
"""

from .augment import AugmentConfig
from .loader import LoaderConfig, ShardStream, StreamLoader

__all__ = ["AugmentConfig", "LoaderConfig", "ShardStream", "StreamLoader"]
