"""``pair.txt``: the view-selection file of MVSNet-format scans.

Layout::

    49                         <- number of reference views
    0                          <- reference view id (0-based)
    10 10 2346.41 1 2036.53 …  <- number of sources, then (source id, score) pairs, best first
    1
    …

Upstream parsers read ``line.split()[1::2]`` and never check the counts, so a file with a wrong
header (one public copy of the DTU pair.txt says 2 instead of 49) silently drops views. Here every
count is checked.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.atomic import atomic_open

__all__ = ["ViewPairs", "read_pair", "write_pair", "format_pair"]


@dataclass(frozen=True)
class ViewPairs:
    """Reference views and their ranked source views.

    Attributes:
        refs: reference view ids, in file order.
        sources: for each reference (same order), the source ids, best first.
        scores: for each reference, the view-selection scores of ``sources``.
    """

    refs: list[int]
    sources: list[list[int]]
    scores: list[list[float]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.refs)

    def sources_of(self, ref: int) -> list[int]:
        """Ranked source ids of reference view ``ref``."""
        try:
            return self.sources[self.refs.index(ref)]
        except ValueError:
            raise MochaInputError(f"view {ref} is not a reference view of this pair file") from None


def read_pair(path: str | os.PathLike, num_views: int | None = None) -> ViewPairs:
    """Read and validate a ``pair.txt``.

    Args:
        path: the file.
        num_views: if given, every id must lie in ``[0, num_views)``; otherwise source ids must be
            among the reference ids.

    Raises:
        MochaInputError: the file does not exist.
        MochaFormatError: a wrong count, a non-integer id, an id out of range, a self pair, a
            duplicate reference or source.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            lines = [(i + 1, ln) for i, ln in enumerate(f.read().splitlines()) if ln.strip()]
    except FileNotFoundError:
        raise MochaInputError(f"{path}: pair file not found") from None
    except UnicodeDecodeError:
        raise MochaFormatError(path, "not a text file (expected a pair.txt)") from None
    if not lines:
        raise MochaFormatError(path, "empty file: expected the number of views on the first line", 1)

    def as_int(lineno: int, tok: str, what: str) -> int:
        try:
            value = int(tok)
        except ValueError:
            raise MochaFormatError(path, f"expected an integer {what}, got {tok!r}", lineno) from None
        return value

    lineno, text = lines[0]
    if len(text.split()) != 1:
        raise MochaFormatError(path, f"expected the number of views alone on the first line, got {text.strip()!r}",
                               lineno)
    count = as_int(lineno, text.strip(), "number of views")
    if count < 1:
        raise MochaFormatError(path, f"the number of views must be positive, got {count}", lineno)
    if len(lines) != 1 + 2 * count:
        raise MochaFormatError(
            path, f"the header says {count} views, so {1 + 2 * count} non-blank lines are expected, "
            f"found {len(lines)}", lineno)
    refs: list[int] = []
    sources: list[list[int]] = []
    scores: list[list[float]] = []
    limit = num_views
    for k in range(count):
        lineno, text = lines[1 + 2 * k]
        if len(text.split()) != 1:
            raise MochaFormatError(path, f"expected a reference view id alone on the line, got {text.strip()!r}",
                                   lineno)
        ref = as_int(lineno, text.strip(), "reference view id")
        if ref < 0 or (limit is not None and ref >= limit):
            raise MochaFormatError(path, f"reference view id {ref} is out of range [0, {limit})", lineno)
        if ref in refs:
            raise MochaFormatError(path, f"reference view {ref} appears twice", lineno)
        lineno, text = lines[2 + 2 * k]
        tokens = text.split()
        n = as_int(lineno, tokens[0], "number of source views")
        if len(tokens) != 1 + 2 * n:
            raise MochaFormatError(path, f"the line says {n} source views, so {1 + 2 * n} numbers are expected, "
                                   f"found {len(tokens)}", lineno)
        src = [as_int(lineno, tok, "source view id") for tok in tokens[1::2]]
        try:
            sc = [float(tok) for tok in tokens[2::2]]
        except ValueError:
            raise MochaFormatError(path, f"expected numeric scores, got {text.strip()!r}", lineno) from None
        for s in src:
            if s < 0 or (limit is not None and s >= limit):
                raise MochaFormatError(path, f"source view id {s} is out of range [0, {limit})", lineno)
            if s == ref:
                raise MochaFormatError(path, f"view {ref} lists itself as a source", lineno)
        if len(set(src)) != len(src):
            raise MochaFormatError(path, f"duplicate source ids for reference {ref}: {src}", lineno)
        refs.append(ref)
        sources.append(src)
        scores.append(sc)
    if num_views is None:
        known = set(refs)
        for k, src in enumerate(sources):
            missing = [s for s in src if s not in known]
            if missing:
                raise MochaFormatError(path, f"source ids {missing} of reference {refs[k]} are not reference views "
                                       f"of this file", lines[2 + 2 * k][0])
    return ViewPairs(refs=refs, sources=sources, scores=scores)


def format_pair(pairs: ViewPairs) -> str:
    """The text of a ``pair.txt``."""
    out = [str(len(pairs.refs))]
    for k, ref in enumerate(pairs.refs):
        src = pairs.sources[k]
        sc = pairs.scores[k] if pairs.scores else [0.0] * len(src)
        out.append(str(ref))
        out.append(" ".join([str(len(src))] + [f"{s} {v:.6g}" for s, v in zip(src, sc, strict=True)]))
    return "\n".join(out) + "\n"


def write_pair(path: str | os.PathLike, pairs: ViewPairs) -> None:
    """Write ``pairs`` atomically."""
    for k, ref in enumerate(pairs.refs):
        if ref in pairs.sources[k]:
            raise MochaInputError(f"{os.fspath(path)}: view {ref} lists itself as a source")
    with atomic_open(path, "w") as f:
        f.write(format_pair(pairs))
