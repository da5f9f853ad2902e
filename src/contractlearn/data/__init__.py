"""Offline data sets: the container, its file formats and the iLQR generator."""

from .dataset import Dataset, validate_arrays

__all__ = ["Dataset", "validate_arrays"]
