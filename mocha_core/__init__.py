"""MoCha building blocks: geometry, volumes, motif attention, update operators. No file I/O."""

__version__ = "0.1.0"
