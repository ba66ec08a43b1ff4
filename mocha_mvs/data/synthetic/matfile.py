"""MATLAB v5 files with a deterministic header, for byte-identical ``ObsMask*.mat`` / ``Plane*.mat``.

``scipy.io.savemat`` writes ``Created on: <date and time>`` into the 116-byte text field of the
v5 header, so two identical runs give different bytes. The data part is deterministic (zlib at a
fixed level), so the text field is overwritten with a fixed one after writing; MATLAB, Octave and
scipy ignore its content.
"""

from __future__ import annotations

import io
import os

import scipy.io

from mocha_mvs.io.atomic import atomic_write_bytes

__all__ = ["write_mat", "HEADER_TEXT"]

HEADER_TEXT = b"MATLAB 5.0 MAT-file, Platform: posix, written by mocha synth (MoCha-MVS)"
_TEXT_BYTES = 116


def write_mat(path: str | os.PathLike, variables: dict, compress: bool = True) -> None:
    """Write ``variables`` as a MATLAB v5 file atomically, with a fixed header text.

    Args:
        path: output ``.mat`` file.
        variables: name -> numpy array (bool arrays are stored as MATLAB ``logical``).
        compress: zlib-compress each variable (as MATLAB's ``save`` does by default).
    """
    buf = io.BytesIO()
    scipy.io.savemat(buf, variables, format="5", do_compression=compress, oned_as="column")
    data = bytearray(buf.getvalue())
    data[:_TEXT_BYTES] = HEADER_TEXT.ljust(_TEXT_BYTES, b" ")
    atomic_write_bytes(path, bytes(data))
