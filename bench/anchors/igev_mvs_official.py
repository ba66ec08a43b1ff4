"""Time the official IGEV-MVS forward (the anchor of ``bench/mvs_speed.py``) in this process.

Started by ``bench/mvs_speed.py --official DIR`` with ``PYTHONPATH`` and the working directory set to
``DIR/IGEV-MVS`` (gangweiX/IGEV, e61a675), under the interpreter given with ``--python``. By hand:

    cd DIR/IGEV-MVS && PYTHONPATH=$PWD PY /path/to/bench/anchors/igev_mvs_official.py \
        --inputs views.npz --iters 32 --threads 2 [--save depth.npy] [--flops]

The model is built as ``evaluate_mvs.py`` builds it (``IGEVMVS(args)``, only ``args.iteration`` is read),
put in eval mode and loaded strictly with the fixture's recipe weights (``../shared/reference/igev_mvs/
keys.tsv``, seed 0), the weights ``bench/mvs_speed.py`` converts for ours. ``views.npz`` is what ours
feeds its own forward: ``images`` (1 x V x 3 x H x W in 0..1), ``intrinsics`` (1 x V x 3 x 3, for H x W),
``cam_T_world`` (1 x V x 4 x 4), ``depth_min`` and ``depth_max`` (float64, [1]). From them this runner
builds what the official test loader gives the model: ``2x - 1`` images (the same arithmetic as our
normalisation), and the 1/4-resolution projections ``[K/4 @ E[:3]; 0 0 0 1]`` in float32 numpy, as
``dtu_yao_eval.py`` does. The output (normalised inverse depth) is turned into depth in float64, as
``evaluate_mvs.py`` does. The official ``torch.cuda.amp.autocast`` blocks are inactive on a CPU (torch
warns and runs float32), so nothing needs patching for CUDA. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from types import SimpleNamespace

from _anchor_common import SHARED, cpu_jiffies, force_timm_offline, peak_rss_gb, recipe_state, versions


def build(iters: int):
    force_timm_offline()
    from core.igev_mvs import IGEVMVS  # the official code, from PYTHONPATH

    model = IGEVMVS(SimpleNamespace(iteration=iters)).eval()
    model.load_state_dict(recipe_state(SHARED / "reference" / "igev_mvs" / "keys.tsv"), strict=True)
    return model


def official_inputs(data, device=None):
    """(imgs dict, proj_matrices dict, depth_min, depth_max) in the official loader's form."""
    import numpy as np
    import torch

    images = torch.as_tensor(data["images"], device=device)
    k = np.array(data["intrinsics"], dtype=np.float32)
    e = np.array(data["cam_T_world"], dtype=np.float32)
    k[..., :2, :] *= 0.25  # level 2 of the loader's pyramid: 1/8 then x2, exactly a quarter
    proj = e.copy()
    proj[..., :3, :4] = np.matmul(k, e[..., :3, :4])
    return ({"level_0": 2 * images - 1.0}, {"level_2": torch.as_tensor(proj, device=device)},
            torch.as_tensor(data["depth_min"], device=device), torch.as_tensor(data["depth_max"], device=device))


def count(inputs: str, iters: int, threads: int) -> dict:
    """The forward's work in GFLOP, counted on the CPU: the warp's NaN asserts and masked writes need data."""
    import numpy as np
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    torch.set_num_threads(threads)
    args = official_inputs(np.load(inputs))
    model = build(iters)
    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model(*args, test_mode=True)
    return {"gflop": counter.get_total_flops() / 1e9, "iters": iters, **versions()}


def run(inputs: str, iters: int, threads: int, save: str | None) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    data = np.load(inputs)
    args = official_inputs(data)
    model = build(iters)
    rss_model = peak_rss_gb()
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CUDA autocast without a GPU warns "disabling" at every block
        busy0, hz = cpu_jiffies()
        c0 = time.process_time()
        t0 = time.perf_counter()
        n = model(*args, test_mode=True)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        busy1, _ = cpu_jiffies()
    dmin, dmax = data["depth_min"].astype(np.float64), data["depth_max"].astype(np.float64)
    n = n[0, 0].double().numpy()
    depth = (1.0 / (1.0 / dmax + n * (1.0 / dmin - 1.0 / dmax))).astype(np.float32)
    if save:
        np.save(save, depth)
    return {"time_s": wall, "cpu_s": cpu, "other_cpu_s": max(0.0, (busy1 - busy0) / hz - cpu),
            "peak_gb": peak_rss_gb(), "peak_after_model_gb": rss_model, "finite": bool(np.isfinite(depth).all()),
            "depth_range": [float(depth.min()), float(depth.max())], **versions()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--inputs", help="npz of the views, as bench/mvs_speed.py writes it")
    p.add_argument("--iters", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--save", default=None, help="write the depth map here (.npy, mm)")
    p.add_argument("--flops", action="store_true", help="count the forward's work instead of timing it")
    a = p.parse_args()
    print(json.dumps(count(a.inputs, a.iters, a.threads) if a.flops else run(a.inputs, a.iters, a.threads, a.save)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
