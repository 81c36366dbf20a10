"""The sb3-pgra benchmark suite (``python -m benchmarks --help``)."""
