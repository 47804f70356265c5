"""A network small enough for tests (32 px images, 2 x 2 patches), as recipe overrides."""

SMALL_NET = [
    "model.image_size=32", "model.width=32", "model.depth=1", "model.heads=2", "model.matching_layers=['self','cross']",
    "model.anchors=2", "model.fine_width=8", "model.controller_width=32", "model.controller_depth=1",
    "train.batch_size=4", "train.log_every=1", "train.val_every=0", "train.threads=1", "schedule.warmup_steps=2",
]
