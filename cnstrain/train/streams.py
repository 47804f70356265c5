"""The training and validation data of a recipe, for one rank (:class:`Streams`)."""

from __future__ import annotations

import torch

from cnsdata.errors import UserError

from ..data import LoaderConfig, ShardStream, StreamLoader
from ..recipe import TrainRecipe


class Streams:
    """The training and validation data of a recipe, for one rank.

    The loader configuration is :meth:`LoaderConfig.from_recipe` of the recipe. Training
    batches come from one :class:`~cnstrain.data.StreamLoader` epoch after epoch (its state,
    saved in checkpoints, is epoch + position + the epoch's shard list). Validation always
    reads the first ``val_batches`` batches of the val split in file order, so every validation
    sees the same samples. With live sources and ``data.rescan_every`` > 0 the manifests are
    re-read every that many steps (a new epoch starts there).
    """

    def __init__(self, recipe: TrainRecipe, rank: int, world_size: int):
        d = recipe.data
        self.recipe, self.rank, self.world_size = recipe, rank, world_size
        self.config = LoaderConfig.from_recipe(recipe)
        self.train = StreamLoader(ShardStream(self.config, "train", rank, world_size), d.workers)
        self._gen = None
        self.live = any(s.live for s in d.sources)
        self.source_samples = [0] * len(d.sources)
        """Training samples drawn from each source so far (this process, since it started)."""

    def _epochs(self):
        while True:
            yield from self.train

    def next_batch(self) -> dict:
        """The next training batch (a new epoch starts when one ends)."""
        if self._gen is None:
            self._gen = self._epochs()
        batch = next(self._gen)
        for i, n in enumerate(torch.bincount(batch["source"], minlength=len(self.source_samples)).tolist()):
            self.source_samples[i] += n
        return batch

    def after_step(self, step: int) -> None:
        """Called after optimiser step ``step``: the live re-scan when it is due."""
        every = self.recipe.data.rescan_every
        if self.live and every and step % every == 0:
            self.close()
            self.train.stream.next_epoch()

    def close(self) -> None:
        """Stop the training DataLoader's workers (the next batch starts them again)."""
        if self._gen is not None:
            self._gen.close()
            self._gen = None

    def val_iter(self):
        """A fresh iterator over the val split, or None when the data has no val samples."""
        try:
            stream = ShardStream(self.config.for_validation(), "val", self.rank, self.world_size)
        except UserError:
            return None
        return iter(StreamLoader(stream, 0))

    @property
    def epoch(self) -> int:
        return self.train.epoch

    @property
    def corrupt_skipped(self) -> int:
        return int(self.train.stats.get("corrupt_shards", 0))

    def state_dict(self) -> dict:
        return self.train.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.close()
        self.train.load_state_dict(state)
