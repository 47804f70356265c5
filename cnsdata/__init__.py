"""cnsdata: build, check and look at datasets for CNSv2 image servoing (no torch needed)."""

__version__ = "0.1.0"
