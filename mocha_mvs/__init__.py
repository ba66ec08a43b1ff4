"""MoCha-MVS: the stereo and MVS heads, data, fusion, evaluation and the ``mocha`` CLI."""

__version__ = "0.1.0"
