"""Temporary alias of :mod:`cnsdata.dataset.dagger` for ``cnstrain/train.py``, which is being
split into a package in another branch and still imports ``cnsdata.dagger``. Remove this file
once that import reads ``cnsdata.dataset.dagger`` (tests/cli/test_packaging.py lists it as the one
exception to the layer rule)."""

from .dataset.dagger import ensure_manifest, load_dagger_recipe  # noqa: F401
