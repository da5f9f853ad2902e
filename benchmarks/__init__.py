"""Benchmarks of contractlearn's stages, outside the package. Run ``python -m benchmarks --help``."""
