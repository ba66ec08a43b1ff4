"""Time the official MoCha-Stereo forward (the anchor of ``bench/stereo_speed.py``) in this process.

Started by ``bench/stereo_speed.py --official DIR`` with ``PYTHONPATH`` and the working directory set to
``DIR/MoCha-Stereo`` (the code of ZYangChen/MoCha-Stereo, "V1.1" at 78c5889), under the
interpreter given with ``--python``. By hand:

    cd DIR/MoCha-Stereo && PYTHONPATH=$PWD PY /path/to/bench/anchors/mocha_stereo_official.py \
        --inputs pair.npz --iters 16 --threads 2 [--save out.npy] [--flops]

The model is built as the official evaluate/demo scripts build it (their argparse defaults, listed in
``../shared/reference/mocha_stereo/README.md``), put in eval mode and loaded strictly with the fixtures'
recipe weights (``keys_v1_1.tsv``, seed 0), so its output is comparable with ours run on the same
weights. ``pair.npz`` holds ``left`` and ``right``, 1 x 3 x H x W float32 in 0..255. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from types import SimpleNamespace

from _anchor_common import SHARED, cpu_jiffies, force_timm_offline, peak_rss_gb, recipe_state, versions

# evaluate_stereo.py / demo.py defaults of the official code (V1.1), i.e. our configs/stereo/official_v1_1.yaml
OFFICIAL_ARGS = dict(max_disp=192, corr_levels=2, corr_radius=4, hidden_dims=[128, 128, 128], n_gru_layers=3,
                     n_downsample=2, mixed_precision=False, slow_fast_gru=False, corr_implementation="reg",
                     shared_backbone=False)


def build(meta: bool = False):
    import torch

    force_timm_offline()
    from core.mocha_stereo import Mocha  # the official code, from PYTHONPATH

    if meta:
        with torch.device("meta"):
            return Mocha(SimpleNamespace(**OFFICIAL_ARGS)).eval()
    model = Mocha(SimpleNamespace(**OFFICIAL_ARGS)).eval()
    model.load_state_dict(recipe_state(SHARED / "reference" / "mocha_stereo" / "keys_v1_1.tsv"), strict=True)
    return model


def count(h: int, w: int, iters: int, inputs: str | None = None, threads: int = 2) -> dict:
    """The forward's work in GFLOP: on the meta device, or on the CPU with ``inputs`` if meta cannot run it."""
    import numpy as np
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    torch.set_num_threads(threads)

    counter = FlopCounterMode(display=False)
    try:
        model = build(meta=True)
        with torch.device("meta"):
            x = torch.zeros(1, 3, h, w)
        with torch.inference_mode(), counter:
            model(x, x, iters=iters, test_mode=True)
        where = "meta"
    except (NotImplementedError, RuntimeError):
        if inputs is None:
            raise
        data = np.load(inputs)
        model = build()
        counter = FlopCounterMode(display=False)
        with torch.inference_mode(), counter:
            model(torch.from_numpy(data["left"]), torch.from_numpy(data["right"]), iters=iters, test_mode=True)
        where = "cpu"
    return {"gflop": counter.get_total_flops() / 1e9, "size": f"{h}x{w}", "iters": iters, "counted_on": where,
            **versions()}


def run(inputs: str, iters: int, threads: int, save: str | None) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    data = np.load(inputs)
    left, right = torch.from_numpy(data["left"]), torch.from_numpy(data["right"])
    model = build()
    rss_model = peak_rss_gb()
    with torch.inference_mode():
        model(left, right, iters=1, test_mode=True)  # warm-up, as ours: oneDNN primitives, allocator
        busy0, hz = cpu_jiffies()
        own0 = time.process_time()
        t0 = time.perf_counter()
        out = model(left, right, iters=iters, test_mode=True)
        wall = time.perf_counter() - t0
        own = time.process_time() - own0
        busy1, _ = cpu_jiffies()
    if save:
        np.save(save, out.float().numpy())
    return {"wall_s": wall, "own_cpu_s": own, "other_cpu_s": max(0.0, (busy1 - busy0) / hz - own),
            "peak_rss_gb": peak_rss_gb(), "peak_after_model_gb": rss_model, "out_mean": float(out.float().mean()),
            **versions()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--inputs", help="npz with left, right (1 x 3 x H x W float32, 0..255)")
    p.add_argument("--size", default=None, help="HxW, for --flops")
    p.add_argument("--iters", type=int, default=16)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--save", default=None, help="write the output disparity here (.npy)")
    p.add_argument("--flops", action="store_true", help="count the forward's work instead of timing it")
    a = p.parse_args()
    if a.flops:
        h, w = (int(v) for v in a.size.lower().split("x"))
        print(json.dumps(count(h, w, a.iters, a.inputs, a.threads)))
    else:
        print(json.dumps(run(a.inputs, a.iters, a.threads, a.save)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
