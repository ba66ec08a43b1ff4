"""Where and in what precision inference and training run: ``--device`` and ``--precision``.

One resolution for every command and for the trainer: ``auto`` is CUDA when torch sees a GPU, else
the CPU; ``cuda`` is GPU 0 (``LOCAL_RANK`` under torchrun, see :mod:`mocha_mvs.engine.distributed`);
``cuda:N`` is that GPU. A GPU asked for on a machine without one is a one-line input error, never a
silent fall-back to the CPU.

Precision is the autocast dtype of the networks' convolutions and matmuls: ``fp32`` (none),
``bf16`` or ``fp16``. Camera maths, warps, lookups and REMP's warp stay in float32 whatever is chosen
(:mod:`mocha_core.precision`), so the choice changes only the speed and the convolutions' rounding.

``cudnn.benchmark`` (:func:`cudnn_benchmark`) is a per-run setting on CUDA only, restored afterwards.
``channels_last`` is not used anywhere: it was never measured (no GPU where this was written), and
the issue asks for it only where measured to win; ``bench/device_check.py`` is where both are to be
measured.

torch is imported inside the functions: the commands put :func:`add_device_arguments` on their
parsers, and ``mocha --help`` builds every parser without loading torch.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

from mocha_mvs.errors import MochaInputError

if TYPE_CHECKING:
    import torch

__all__ = ["DEVICE_CHOICES", "PRECISIONS", "resolve_device", "autocast_context", "autocast_dtype",
           "cudnn_benchmark", "add_device_arguments"]

DEVICE_CHOICES = ("auto", "cpu", "cuda")
PRECISIONS = ("fp32", "bf16", "fp16")
_DTYPE_NAMES = {"bf16": "bfloat16", "fp16": "float16"}


def resolve_device(name: str | torch.device = "auto", *, local_rank: int = 0) -> torch.device:
    """``auto`` / ``cpu`` / ``cuda`` / ``cuda:N`` -> a :class:`torch.device`.

    ``cuda`` without an index is GPU ``local_rank`` (0 outside torchrun).

    Raises:
        MochaInputError: an unknown name, or CUDA asked for where torch sees no GPU.

    Example:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    import torch

    text = str(name)
    if text == "auto":
        text = "cuda" if torch.cuda.is_available() else "cpu"
    if text == "cpu":
        return torch.device("cpu")
    if text == "cuda" or text.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise MochaInputError(f"--device {name}: torch sees no CUDA GPU here (torch {torch.__version__}); "
                                  "use --device cpu or auto")
        try:
            dev = torch.device(text) if text != "cuda" else torch.device("cuda", local_rank)
        except RuntimeError:
            raise MochaInputError(f"--device {name}: expected cuda or cuda:N") from None
        index = dev.index or 0
        if index >= torch.cuda.device_count():
            raise MochaInputError(f"--device {name}: GPU {index} asked for, torch sees "
                                  f"{torch.cuda.device_count()}")
        return torch.device("cuda", index)
    raise MochaInputError(f"--device {name!r}: expected auto, cpu, cuda or cuda:N")


def autocast_dtype(precision: str) -> torch.dtype | None:
    """The autocast dtype of a precision name (``None`` for ``fp32``)."""
    if precision == "fp32":
        return None
    if precision not in _DTYPE_NAMES:
        raise MochaInputError(f"--precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    import torch

    return getattr(torch, _DTYPE_NAMES[precision])


def autocast_context(precision: str, device: torch.device | str):
    """A fresh context manager: ``torch.autocast`` on ``device``'s type in ``precision``, or a no-op."""
    import torch

    dtype = autocast_dtype(precision)
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=dtype)


@contextlib.contextmanager
def cudnn_benchmark(device: torch.device | str, *, enabled: bool = True):
    """Within the block, ``torch.backends.cudnn.benchmark = enabled`` on a CUDA ``device``; restored on exit.

    Benchmark mode times every cuDNN algorithm for each new convolution shape and keeps the fastest,
    so it pays off only where shapes repeat: ``mocha mvs`` runs one image size for every view, and the
    update operator repeats its shapes every iteration. It is left off under
    ``torch.use_deterministic_algorithms`` (the timed choice may differ between runs), and nothing
    changes off CUDA. Whether it wins is unmeasured here (no GPU); ``bench/device_check.py`` is where
    it is to be measured.

    Yields:
        whether the flag was set (False off CUDA or under deterministic algorithms).
    """
    import torch

    if torch.device(device).type != "cuda" or (enabled and torch.are_deterministic_algorithms_enabled()):
        yield False
        return
    before = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = enabled
    try:
        yield True
    finally:
        torch.backends.cudnn.benchmark = before


def add_device_arguments(p, *, default_device: str = "auto", default_precision: str = "fp32",
                         precision_help: str | None = None) -> None:
    """``--device`` and ``--precision`` on an argparse parser (one wording for every command).

    ``precision_help`` replaces the wording of ``--precision`` where it means something else
    (``mocha fuse``, whose checks are geometry).
    """
    p.add_argument("--device", default=default_device,
                   help=f"auto (CUDA if torch sees a GPU, else CPU), cpu, cuda or cuda:N (default {default_device})")
    p.add_argument("--precision", default=default_precision, choices=PRECISIONS,
                   help=(precision_help or "autocast dtype of the convolutions; camera maths and warps stay float32")
                   + f" (default {default_precision})")
