"""Regions that must run in fp32 under autocast, at no cost where autocast is off."""

from __future__ import annotations

import contextlib

import torch


def full_precision(device_type: str):
    """A context in which autocast is off: ``torch.autocast(enabled=False)`` where autocast is
    on for ``device_type``, else nothing (entering and leaving an autocast context costs about
    as much as a small tensor operation, and a closed-loop step passes through some forty such
    regions, none of them under autocast unless the policy asks for it)."""
    if torch.is_autocast_enabled(device_type):
        return torch.autocast(device_type=device_type, enabled=False)
    return contextlib.nullcontext()
