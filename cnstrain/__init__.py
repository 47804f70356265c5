"""cnstrain: train and evaluate the CNSv2 servo policy on cnsdata datasets."""

__version__ = "0.1.0"
