"""What changes with the optimiser step, as pure functions of the step and the recipe: the
learning rate (linear warm-up, then cosine decay) and the teacher-forcing share of the matches.
Pure functions of the step keep resumption exact: nothing here is checkpointed."""

from __future__ import annotations

import math

from ..recipe import TrainRecipe


def lr_at(step: int, recipe: TrainRecipe) -> float:
    """Learning rate of optimiser step ``step`` (0-based): linear warm-up over
    ``schedule.warmup_steps``, then cosine decay to ``schedule.min_lr_ratio * optim.lr`` at
    ``train.steps``."""
    base, s = recipe.optim.lr, recipe.schedule
    if step < s.warmup_steps:
        return base * (step + 1) / s.warmup_steps
    span = max(1, recipe.train.steps - s.warmup_steps)
    progress = min(1.0, (step - s.warmup_steps) / span)
    return base * (s.min_lr_ratio + (1 - s.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def teacher_at(step: int, recipe: TrainRecipe) -> float:
    """Share of the ground-truth matches in the controller's S at optimiser step ``step``
    (``train.teacher_matches_steps``): 1 at step 0, falling linearly to 0; 0 when off."""
    n = recipe.train.teacher_matches_steps
    return max(0.0, 1.0 - step / n) if n else 0.0
