"""A dataset's scenes in other formats (USD). Imports any layer below it (see :mod:`cnsdata`)."""
