"""The file names the DTU evaluation reads, ``{method}{scan:03d}_l3.ply``, and the one default method.

``mocha fuse --out-dir`` writes these names and ``mocha eval-dtu --pred DIR`` looks for them, so both
take their default ``--method`` from :data:`DEFAULT_METHOD`: with the defaults, what the one writes the
other finds. This module imports nothing, so that the CLI's argument parsers can quote the default
without loading the library.

>>> official_name(DEFAULT_METHOD, 24)
'mocha024_l3.ply'
"""

from __future__ import annotations

__all__ = ["DEFAULT_METHOD", "official_name"]

DEFAULT_METHOD = "mocha"


def official_name(method: str, scan: int) -> str:
    """The DTU evaluation's file name of ``scan``, ``{method}{scan:03d}_l3.ply`` (``BaseEvalMain_web.m``)."""
    return f"{method}{scan:03d}_l3.ply"
