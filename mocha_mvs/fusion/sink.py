"""Where fusion puts its points, view after view: all in memory, or streamed into a PLY file.

Both backends ask a sink for room for one view's points (:meth:`reserve`, ``m`` points), fill it, and
hand it back (:meth:`commit`). :class:`MemorySink` is the :class:`~mocha_mvs.fusion.fuse.FusionResult`'s
own PLY records, sized for every pixel of the scan (``np.empty``: pages become resident as points are
written). :class:`PlySink` fills two view-sized buffers in turn and streams each to a
:class:`~mocha_mvs.io.ply.PointStream` while the checks of the next view run, so the file is on disk
when the last view is done and no scan-sized buffer exists.
"""

from __future__ import annotations

import numpy as np

from mocha_mvs.io.ply import PointStream, point_buffer

__all__ = ["MemorySink", "PlySink"]


class MemorySink:
    """All the points in one buffer of PLY records (``vertex``), with their pixel indices if kept."""

    def __init__(self, bound: int, *, keep_pixels: bool):
        self.vertex = point_buffer(bound)
        self.keep_pixels = keep_pixels
        self.pixels = np.empty(bound if keep_pixels else 0, dtype=np.int32)
        self.count = 0

    def reserve(self, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(xyz m x 3 float32, rgb m x 3 uint8, pixels m int32 or None) to fill with the next m points."""
        records = self.vertex[self.count:self.count + m]
        return records["xyz"], records["rgb"], self.pixels[self.count:self.count + m] if self.keep_pixels else None

    def commit(self, m: int) -> None:
        self.count += m


class PlySink:
    """Points streamed to ``stream`` through two buffers of ``most`` records (the most one view can give)."""

    def __init__(self, stream: PointStream, most: int):
        self.stream = stream
        self._buffers = [point_buffer(most), point_buffer(most)]
        self._pending = [None, None]
        self._turn = 0

    def reserve(self, m: int) -> tuple[np.ndarray, np.ndarray, None]:
        if m > len(self._buffers[self._turn]):
            raise ValueError(f"{m} points from one view, more than its {len(self._buffers[self._turn])} pixels")
        if self._pending[self._turn] is not None:
            self._pending[self._turn].result()  # this buffer's previous view is written
        records = self._buffers[self._turn][:m]
        return records["xyz"], records["rgb"], None

    def commit(self, m: int) -> None:
        self._pending[self._turn] = self.stream.write(self._buffers[self._turn][:m])
        self._turn = 1 - self._turn
