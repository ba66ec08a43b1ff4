"""Classical (non-learned) baselines on ``mocha synth`` data: does the data have matchable texture?

A learned model that fails on the synthetic scans may be failing on the data, not on its own: if
textureless or aliased surfaces leave nothing to match, no network will do well. These baselines
answer that without any training.

* ``mvs``: winner-take-all plane sweep at full image resolution with ZNCC over a ``window x window``
  box, with the network's planes (``inverse_depth_hypotheses`` over the reference cam file's range) and
  its sources (the first ``views - 1`` of pair.txt). Scored against ``Depths_raw`` on the GT-valid
  pixels, beside the "oracle plane" (the hypothesis nearest to GT), the quantisation floor any WTA
  over these planes has, so the two rows separate matching error from plane spacing. Also the share
  of "flat" GT pixels (reference window std < ``FLAT_STD``) and the WTA error on the textured rest,
  which tells missing texture apart from a matching or geometry problem.
* ``stereo``: OpenCV StereoSGBM on the synthetic rectified pairs (``stereo/scanN/VIEW/``), with the
  settings and the hole filling of ``mocha demo --stereo``; EPE and bad-1/2/3 over valid GT, and
  SGBM's density before filling.

It lives in tools/ because it is a diagnostic of the data set, not part of the product: nothing in
``mocha_mvs`` depends on it, and it is slow (a dense sweep in torch on the CPU).

    python tools/classical_baseline.py mvs ROOT --scans 1 --views 5 --num-depths 32 [--json OUT]
    python tools/classical_baseline.py stereo ROOT --scans 1 [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F

# ITU-R BT.601 luma, the weights of OpenCV's RGB2GRAY, so both baselines see the same grey images.
_LUMA = (0.299, 0.587, 0.114)
# Variance floor of the ZNCC denominator for [0, 1] images: a flat window (variance ~0) then scores
# ~0 instead of dividing noise by noise.
_VAR_EPS = 1e-6
# A reference window whose grey std is below this (~2.5 of 255 levels) is "flat": nothing to match,
# whatever the cost. The tables report how many GT pixels are flat and the WTA error on the others.
FLAT_STD = 0.01


def _box_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    # count_include_pad=False: border windows average only the pixels they cover, not zero padding.
    return F.avg_pool2d(x, window, stride=1, padding=window // 2, count_include_pad=False)


def window_std(image: torch.Tensor, window: int) -> torch.Tensor:
    """H x W standard deviation of an H x W image over the ``window x window`` box of each pixel."""
    x = image.reshape(1, 1, *image.shape).float()
    mu = _box_mean(x, window)
    return (_box_mean(x * x, window) - mu * mu).clamp_min(0.0).sqrt()[0, 0]


def zncc_plane_sweep(ref: torch.Tensor, srcs: list[torch.Tensor], K_ref: torch.Tensor, K_srcs: list[torch.Tensor],
                     src_T_refs: list[torch.Tensor], depths: torch.Tensor, window: int = 5,
                     chunk: int = 16) -> torch.Tensor:
    """Mean ZNCC between the reference and each source warped at each fronto-parallel plane.

    Args:
        ref: H x W grey reference image.
        srcs: Hs x Ws grey source images.
        K_ref: 3 x 3 for the reference image; K_srcs: 3 x 3 per source, for its image.
        src_T_refs: 4 x 4 per source (``mocha_core.geometry.relative_pose``).
        depths: D plane depths.
        window: odd box size of the ZNCC.
        chunk: planes warped at once (bounds memory at about ``chunk x H x W`` floats per buffer).

    Returns:
        D x H x W score in [-1, 1]: the ZNCC averaged over the sources whose window lies inside the
        source image at that plane; -1 where no source does.
    """
    from mocha_core.geometry import plane_sweep_warp

    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd number, got {window}")
    h, w = ref.shape
    r = ref.reshape(1, 1, h, w).float()
    mu_r = _box_mean(r, window)
    var_r = (_box_mean(r * r, window) - mu_r * mu_r).clamp_min(0.0)
    out = torch.empty(depths.numel(), h, w)
    for lo in range(0, depths.numel(), chunk):
        planes = depths[lo:lo + chunk].reshape(1, -1).float()
        d = planes.shape[1]
        total = torch.zeros(d, 1, h, w)
        count = torch.zeros(d, 1, h, w)
        for src, K_src, src_T_ref in zip(srcs, K_srcs, src_T_refs, strict=True):
            # The output size of a B x D plane warp is the source's: pass per-pixel planes at the
            # reference size so sources of another size still land on the reference grid.
            per_pixel = planes[:, :, None, None].expand(1, d, h, w)
            warped, inside = plane_sweep_warp(src.reshape(1, 1, *src.shape).float(), K_src[None].float(),
                                              K_ref[None].float(), src_T_ref[None].float(), per_pixel,
                                              return_mask=True)
            s = warped[0].permute(1, 0, 2, 3)  # D x 1 x H x W
            mu_s = _box_mean(s, window)
            var_s = (_box_mean(s * s, window) - mu_s * mu_s).clamp_min(0.0)
            cov = _box_mean(r * s, window) - mu_r * mu_s
            zncc = cov / torch.sqrt((var_r + _VAR_EPS) * (var_s + _VAR_EPS))
            # A window that reaches outside the source mixes in the warp's zero padding, whose edge
            # correlates with anything; only whole windows vote.
            valid = _box_mean(inside[0].float()[:, None], window) > 1.0 - 1e-6
            total += torch.where(valid, zncc, torch.zeros_like(zncc))
            count += valid.float()
        out[lo:lo + d] = torch.where(count > 0, total / count.clamp_min(1.0), torch.full_like(total, -1.0))[:, 0]
    return out


def wta_depth(scores: torch.Tensor, depths: torch.Tensor) -> torch.Tensor:
    """H x W depth of the best-scoring plane of a D x H x W score."""
    return depths.reshape(-1)[scores.argmax(dim=0)]


def oracle_depth(gt: np.ndarray, depths: np.ndarray) -> np.ndarray:
    """The plane nearest to GT at each pixel (in depth): the best any WTA over these planes can do."""
    planes = np.sort(np.asarray(depths, dtype=np.float64))
    g = np.asarray(gt, dtype=np.float64)
    hi = np.clip(np.searchsorted(planes, g), 1, planes.size - 1)
    below, above = planes[hi - 1], planes[hi]
    return np.where(np.abs(g - below) <= np.abs(above - g), below, above)


def depth_metrics(preds: list[np.ndarray], gts: list[np.ndarray]) -> dict[str, float]:
    """Pixel-pooled errors on GT-valid pixels (mm): mean and median |err|, % < 2 mm, % < 4 mm."""
    from mocha_mvs.demo import depth_errors

    out = depth_errors(preds, gts)
    out["n_pixels"] = int(sum(int(((g > 0) & (p > 0) & np.isfinite(p)).sum()) for p, g in zip(preds, gts, strict=True)))
    return out


def _grey(image_chw: torch.Tensor) -> torch.Tensor:
    return sum(c * image_chw[i] for i, c in enumerate(_LUMA))


def run_mvs(root: str | os.PathLike, scans=(1,), views: int = 5, num_depths: int = 32, window: int = 5,
            ref_views=None, max_refs: int | None = None, chunk: int = 16, say=print) -> dict:
    """The plane-sweep baseline on the test layout of ``root``; returns per-view and pooled metrics."""
    from mocha_core.geometry import inverse_depth_hypotheses, relative_pose
    from mocha_mvs.data.dtu import MVSTestDataset
    from mocha_mvs.data.synthetic import layouts
    from mocha_mvs.errors import MochaInputError
    from mocha_mvs.io.pfm import read_pfm

    rows = []
    pooled: dict[str, list[np.ndarray]] = {"wta": [], "oracle": [], "gt": [], "textured_gt": []}
    for scan in scans:
        # The dataset of `mocha mvs`, so the sources and the depth range are the network's.
        dataset = MVSTestDataset([layouts.test_scan_dir(root, scan)], num_views=views, ref_views=ref_views)
        if len(dataset) == 0:
            raise MochaInputError(f"{layouts.test_scan_dir(root, scan)}: no reference view to run")
        for index in range(len(dataset) if max_refs is None else min(max_refs, len(dataset))):
            item = dataset[index]
            ref = int(item["view_ids"][0])
            gt_path = layouts.depth_raw_path(root, scan, ref)
            gt = read_pfm(gt_path).astype(np.float64)
            h, w = item["images"].shape[-2:]
            if gt.shape != (h, w):
                raise MochaInputError(f"{gt_path}: GT depth is {gt.shape[1]}x{gt.shape[0]}, the image {w}x{h}")
            gt = np.where(np.isfinite(gt), gt, 0.0)
            depths = inverse_depth_hypotheses(item["depth_min"][None], item["depth_max"][None], num_depths)[0]
            grey = [_grey(img) for img in item["images"]]
            K, poses = item["intrinsics"], item["cam_T_world"]
            scores = zncc_plane_sweep(grey[0], grey[1:], K[0], list(K[1:]),
                                      [relative_pose(p[None], poses[0][None])[0] for p in poses[1:]],
                                      depths, window=window, chunk=chunk)
            pred = wta_depth(scores, depths).numpy().astype(np.float64)
            oracle = oracle_depth(gt, depths.numpy())
            textured = window_std(grey[0], window).numpy() >= FLAT_STD
            row = {"scan": int(scan), "ref": ref, "sources": [int(v) for v in item["view_ids"][1:]],
                   "depth_min": float(item["depth_min"]), "depth_max": float(item["depth_max"]),
                   "wta": depth_metrics([pred], [gt]), "oracle": depth_metrics([oracle], [gt]),
                   "flat_pct": float(100 * np.mean(~textured[gt > 0])) if (gt > 0).any() else math.nan,
                   "wta_textured": depth_metrics([pred], [np.where(textured, gt, 0.0)])}
            rows.append(row)
            pooled["wta"].append(pred)
            pooled["oracle"].append(oracle)
            pooled["gt"].append(gt)
            pooled["textured_gt"].append(np.where(textured, gt, 0.0))
    n_gt = sum(int((g > 0).sum()) for g in pooled["gt"])
    n_textured = sum(int((g > 0).sum()) for g in pooled["textured_gt"])
    result = {"root": os.fspath(root), "views": views, "num_depths": num_depths, "window": window,
              "flat_std": FLAT_STD, "rows": rows,
              "pooled": {"wta": depth_metrics(pooled["wta"], pooled["gt"]),
                         "oracle": depth_metrics(pooled["oracle"], pooled["gt"]),
                         "flat_pct": 100.0 * (1 - n_textured / n_gt) if n_gt else math.nan,
                         "wta_textured": depth_metrics(pooled["wta"], pooled["textured_gt"])}}
    say(format_mvs_table(result))
    return result


def _fmt(x: float, digits: int = 2) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.{digits}f}"


def _mvs_cells(m: dict) -> list[str]:
    return [_fmt(m["abs_err_mm"]), _fmt(m["median_err_mm"]), _fmt(m["pct_2mm"], 1), _fmt(m["pct_4mm"], 1)]


def _texture_cells(m: dict) -> list[str]:
    return [_fmt(m["flat_pct"], 1), _fmt(m["wta_textured"]["median_err_mm"]), _fmt(m["wta_textured"]["pct_4mm"], 1)]


def format_mvs_table(result: dict) -> str:
    head = ["scan", "ref", "sources", "range mm", "GT px", "WTA mean", "WTA median", "WTA <2mm %", "WTA <4mm %",
            "oracle mean", "oracle median", "oracle <2mm %", "oracle <4mm %", "flat %", "textured WTA median",
            "textured WTA <4mm %"]
    lines = [f"ZNCC plane sweep, {result['views']} views, {result['num_depths']} planes, window {result['window']} "
             "(|err| in mm on GT-valid pixels; oracle = the plane nearest to GT; flat = reference window std "
             f"< {result['flat_std']} of the [0, 1] grey range, textured = the other GT pixels)", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in result["rows"]:
        cells = [str(row["scan"]), str(row["ref"]), " ".join(map(str, row["sources"])),
                 f"{row['depth_min']:.0f}-{row['depth_max']:.0f}", str(row["wta"]["n_pixels"]),
                 *_mvs_cells(row["wta"]), *_mvs_cells(row["oracle"]), *_texture_cells(row)]
        lines.append("| " + " | ".join(cells) + " |")
    p = result["pooled"]
    lines.append("| " + " | ".join(["**pooled**", "", "", "", str(p["wta"]["n_pixels"]), *_mvs_cells(p["wta"]),
                                    *_mvs_cells(p["oracle"]), *_texture_cells(p)]) + " |")
    return "\n".join(lines)


def sgbm_pair(left: np.ndarray, right: np.ndarray, gt: np.ndarray, valid: np.ndarray,
              max_disp: int = 0) -> tuple[dict, np.ndarray, np.ndarray]:
    """StereoSGBM scored as ``mocha demo --stereo`` scores it.

    Args:
        left, right: H x W x 3 uint8 RGB rectified pair.
        gt, valid: H x W GT disparity (px) and the pixels to score.
        max_disp: SGBM search range (rounded up to a multiple of 16); 0: the smallest multiple of 16
            whose disparities ``0 .. num - 1`` reach the GT maximum.

    Returns:
        (metrics, raw, filled): ``stereo_metrics`` of the filled map plus ``density`` (% of scored pixels
        SGBM gives a value before filling), ``bad_2.0_own_pixels`` and ``max_disp``; the raw map (NaN =
        none) and the filled one.
    """
    from mocha_mvs.demo import fill_holes, sgbm_disparity
    from mocha_mvs.evaluation.metrics import stereo_metrics

    if max_disp <= 0:
        # SGBM searches 0 .. num - 1, so num must exceed the GT maximum, not just reach it.
        max_disp = int(np.ceil(np.max(gt[valid]))) + 1 if valid.any() else 16
    num = int(np.ceil(max_disp / 16.0)) * 16
    raw = sgbm_disparity(left, right, max_disp=num)
    filled = fill_holes(raw)
    metrics = stereo_metrics(filled, gt, valid)
    metrics["bad_2.0_own_pixels"] = stereo_metrics(raw, gt, valid & np.isfinite(raw))["bad_2.0"]
    metrics["density"] = float(100 * np.mean(np.isfinite(raw[valid]))) if valid.any() else math.nan
    metrics["max_disp"] = num
    return metrics, raw, filled


def run_stereo(root: str | os.PathLike, scans=None, max_disp: int = 0, say=print) -> dict:
    """StereoSGBM on every synthetic stereo pair of ``root`` (or of ``scans``); per-pair and pooled metrics."""
    from mocha_mvs.data.stereo_datasets import StereoDataset
    from mocha_mvs.evaluation.metrics import StereoEvaluator

    dataset = StereoDataset("synthetic", root, scenes=scans)
    pooled = StereoEvaluator()
    rows, n_valid, n_dense = [], 0, 0
    for index, (left_path, _, _, _) in enumerate(dataset.samples):
        item = dataset[index]
        # The dataset hands back the 8-bit values as floats; SGBM needs them as uint8 again.
        left = item["left"].permute(1, 2, 0).numpy().astype(np.uint8)
        right = item["right"].permute(1, 2, 0).numpy().astype(np.uint8)
        gt, valid = item["disp"][0].numpy().astype(np.float64), item["valid"][0].numpy()
        metrics, raw, filled = sgbm_pair(left, right, gt, valid, max_disp)
        pooled.process(filled, gt, valid)
        n_valid += int(valid.sum())
        n_dense += int(np.isfinite(raw[valid]).sum())
        pair_dir = os.path.dirname(left_path)
        rows.append({"pair": os.path.relpath(pair_dir, os.path.join(os.fspath(root), "stereo")),
                     "gt_max": float(gt[valid].max()) if valid.any() else math.nan, **metrics})
    total = pooled.evaluate()
    total["density"] = 100.0 * n_dense / n_valid if n_valid else math.nan
    result = {"root": os.fspath(root), "rows": rows, "pooled": total}
    say(format_stereo_table(result))
    return result


def format_stereo_table(result: dict) -> str:
    head = ["pair", "GT max px", "search px", "density %", "EPE px", "bad-1 %", "bad-2 %", "bad-3 %",
            "bad-2 own px %"]
    lines = ["StereoSGBM (mocha demo settings; holes filled, scored on every valid GT pixel)", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def cells(m: dict) -> list[str]:
        return [_fmt(m["density"], 1), _fmt(m["epe"]), _fmt(m["bad_1.0"], 1), _fmt(m["bad_2.0"], 1),
                _fmt(m["bad_3.0"], 1)]

    for row in result["rows"]:
        lines.append("| " + " | ".join([row["pair"], _fmt(row["gt_max"], 1), str(row["max_disp"]), *cells(row),
                                        _fmt(row["bad_2.0_own_pixels"], 1)]) + " |")
    lines.append("| " + " | ".join(["**pooled**", "", "", *cells(result["pooled"]), ""]) + " |")
    return "\n".join(lines)


def _write_json(path: str, result: dict) -> None:
    from mocha_mvs.io.atomic import atomic_open

    with atomic_open(path, "w") as f:
        json.dump(result, f, indent=1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    mvs = sub.add_parser("mvs", help="ZNCC plane sweep on the test layout, against Depths_raw")
    mvs.add_argument("root", help="a mocha synth output root")
    mvs.add_argument("--scans", type=int, nargs="+", default=[1])
    mvs.add_argument("--views", type=int, default=5, help="reference + sources, as mocha mvs --views")
    mvs.add_argument("--num-depths", type=int, default=32, help="planes, as the network's num_depths")
    mvs.add_argument("--window", type=int, default=5, help="odd ZNCC box size")
    mvs.add_argument("--ref-views", type=int, nargs="+", default=None)
    mvs.add_argument("--max-refs", type=int, default=None, help="only the first N reference views of each scan")
    mvs.add_argument("--chunk", type=int, default=16, help="planes warped at once")
    st = sub.add_parser("stereo", help="StereoSGBM on the stereo/ layout")
    st.add_argument("root", help="a mocha synth --stereo output root")
    st.add_argument("--scans", type=int, nargs="+", default=None, help="default: every scan under stereo/")
    st.add_argument("--max-disp", type=int, default=0, help="SGBM search range; 0: from each pair's GT maximum")
    for p in (mvs, st):
        p.add_argument("--json", default=None, help="also write the numbers to this file")
        p.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args(argv)

    from mocha_mvs.errors import MochaError

    torch.set_num_threads(args.threads)
    try:
        if args.command == "mvs":
            if args.views < 2 or args.num_depths < 2 or args.window < 1 or args.window % 2 == 0:
                raise SystemExit("need --views >= 2, --num-depths >= 2 and an odd --window >= 1")
            result = run_mvs(args.root, args.scans, args.views, args.num_depths, args.window, args.ref_views,
                             args.max_refs, args.chunk)
        else:
            result = run_stereo(args.root, args.scans, args.max_disp)
    except MochaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        _write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
