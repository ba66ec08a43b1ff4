"""The official codes' recorded fixtures of ``shared/reference``: MoCha-Stereo V1.0/V1.1
(``mocha_stereo/``) and IGEV-MVS (``igev_mvs/``), rebuilt from the weight recipe, run and compared
stage by stage.

``reference`` is the folder that holds ``random_weights.py`` and the two fixture folders. The
tolerances are the fixtures' READMEs': absolute per stage for MoCha-Stereo (about 10x the spread
measured between CPU thread counts, oneDNN on/off and float64), and ``10 * max(max_abs_diff_threads2,
1e-6 * max|ref|)`` per stage for IGEV-MVS. Both are float32 CPU figures; the READMEs expect GPU
differences of the same order with TF32 off.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import torch

from mocha_mvs.checkpoints import load_state_strict
from mocha_mvs.convert import convert_official
from mocha_mvs.convert_igev_mvs import convert_igev_mvs
from mocha_mvs.heads import DictRecorder
from mocha_mvs.mvs import MochaMVS
from mocha_mvs.stereo import MochaStereo

__all__ = ["STEREO_TOLERANCES", "recipe", "official_state", "stereo_model", "stereo_fixture", "stereo_inputs",
           "run_stereo", "stage_error", "igev_fixture", "igev_model", "igev_inputs", "run_igev",
           "igev_stage_errors", "failures"]

# ../shared/reference/mocha_stereo/README.md, "Suggested end-to-end absolute tolerances".
STEREO_TOLERANCES = {
    "feat_left_cat0": 2e-4, "feat_left_1": 2e-4, "feat_left_2": 1e-4, "feat_left_3": 2e-5,
    "match_left": 2e-4, "match_right": 2e-4, "gwc_att": 1e-4,
    "mca_1": 5e-4, "mca_2": 1e-4, "geo_G": 5e-6, "d0": 1e-4, "geo_feat_it1": 5e-3,
    "disp_q_it1": 2e-4, "disp_q_it4": 2e-4, "disp_q_iters": 2e-4,
    "pre_remp": 5e-4, "remp_r": 2e-4, "final": 2e-4,
    "pre_remp_iters1": 5e-4, "final_iters1": 2e-4,
}


def recipe(reference: str | Path):
    """The fixtures' weight recipe, ``reference/random_weights.py``, as a module."""
    spec = importlib.util.spec_from_file_location("random_weights", Path(reference) / "random_weights.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def official_state(reference: str | Path, keys_file: str) -> dict[str, torch.Tensor]:
    """The recipe's weights (seed 0, gain 1) for ``reference/keys_file``, under the official names with
    DataParallel's ``module.`` prefix, as the official trainers save them."""
    rw = recipe(reference)
    state = rw.make_state_dict(rw.read_keys(str(Path(reference) / keys_file)), seed=0, gain=1.0)
    return {"module." + k: v for k, v in state.items()}


# ---------------------------------------------------------------------------------------------- stereo


def stereo_model(reference: str | Path, variant: str):
    """``(config, model)``: ours, converted from the recipe weights of ``variant`` (``v1_0`` or ``v1_1``),
    in eval mode on the CPU."""
    official = official_state(reference, f"mocha_stereo/keys_{variant}.tsv")
    config, state = convert_official(official, f"recipe {variant}")
    del official
    with torch.device("meta"):  # skip the random init of 97 M parameters that the load overwrites
        model = MochaStereo(config).eval()
    model.load_state_dict(state, strict=True, assign=True)
    return config, model


def stereo_fixture(reference: str | Path, variant: str) -> dict[str, np.ndarray]:
    """Every recorded array of ``mocha_stereo/fixture_{variant}.npz``."""
    with np.load(Path(reference) / "mocha_stereo" / f"fixture_{variant}.npz") as fx:
        return {k: fx[k] for k in fx.files}


def stereo_inputs(fx: dict[str, np.ndarray], device: str | torch.device = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """The recorded crops as the forward takes them: ``left, right`` 1 x 3 x 128 x 256 float in [0, 255]."""
    return tuple(torch.from_numpy(fx[k])[None].float().to(device) for k in ("left", "right"))


def run_stereo(model: MochaStereo, left: torch.Tensor, right: torch.Tensor) -> dict[str, np.ndarray]:
    """The fixture's two calls (``iters=4`` and ``iters=1``) without gradients; returns every stage
    under the fixture's names, plus ``output`` (the iters=4 estimate), as CPU arrays."""
    recorder4, recorder1 = DictRecorder(), DictRecorder()
    with torch.no_grad():
        out4 = model(left, right, iters=4, recorder=recorder4).estimate
        model(left, right, iters=1, recorder=recorder1)
    rec1 = recorder1.values
    ours = {k: v.detach().cpu().numpy() for k, v in recorder4.values.items()}
    ours["disp_q_it1"] = ours["disp_q_iters"][0]
    ours["disp_q_it4"] = ours["disp_q_iters"][3]
    ours["pre_remp_iters1"] = rec1["pre_remp"].detach().cpu().numpy()
    ours["final_iters1"] = rec1["final"].detach().cpu().numpy()
    ours["output"] = out4.detach().cpu().numpy()
    return ours


def stage_error(ours: dict[str, np.ndarray], ref: dict[str, np.ndarray], key: str) -> float:
    """max |ours - ref| of one stage, in float64; raises ``ValueError`` when the shapes differ."""
    if ours[key].shape != ref[key].shape:
        raise ValueError(f"{key}: shape {ours[key].shape}, the reference's {ref[key].shape}")
    return float(np.abs(ours[key].astype(np.float64) - ref[key].astype(np.float64)).max())


# ---------------------------------------------------------------------------------------------- IGEV-MVS


def igev_fixture(reference: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """``(arrays, meta)``: ``igev_mvs/fixture.npz`` and ``igev_mvs/fixture.json``."""
    folder = Path(reference) / "igev_mvs"
    with np.load(folder / "fixture.npz") as data:
        arrays = {k: data[k] for k in data.files}
    return arrays, json.loads((folder / "fixture.json").read_text())


def igev_model(official: dict[str, torch.Tensor], timm_stem_act: bool, iters: int = 4):
    """``(config, model)``: ours, converted from the official-format ``official`` weights of the timm >= 0.6
    network (``timm_stem_act``) or the timm 0.5.4 one, in eval mode on the CPU."""
    config, state = convert_igev_mvs(official, "recipe", timm_stem_act=timm_stem_act, iters=iters)
    model = MochaMVS(config)
    load_state_strict(model, state, "converted")
    return config, model.eval()


def igev_inputs(fx: dict[str, np.ndarray], device: str | torch.device = "cpu") -> tuple[torch.Tensor, ...]:
    """The forward's inputs: images 1 x 5 x 3 x 128 x 160 in [0, 1], K 1 x 5 x 3 x 3, cam_T_world
    1 x 5 x 4 x 4, depth_min and depth_max (1,) float64."""
    images = torch.from_numpy(fx["input/imgs_uint8"]).float() / 255.0  # V x 3 x H x W
    tensors = (images[None], torch.from_numpy(fx["input/K"])[None], torch.from_numpy(fx["input/E"])[None],
               torch.from_numpy(fx["input/depth_min"]), torch.from_numpy(fx["input/depth_max"]))
    return tuple(t.to(device) for t in tensors)


def run_igev(model: MochaMVS, inputs: tuple, iters: int, record: bool = True):
    """``(stages, output)`` of one forward without gradients: the recorded stages (when ``record``)
    plus ``out_iters{iters}/disp_up`` and ``out_iters{iters}/depth``, the fixture's output names."""
    recorder = DictRecorder() if record else None
    with torch.no_grad():
        out = model(*inputs, iters=iters, **({"recorder": recorder} if record else {}))
    stages = dict(recorder.values) if record else {}
    stages.update({f"out_iters{iters}/disp_up": out.estimate, f"out_iters{iters}/depth": out.depth})
    return stages, out


def igev_stage_errors(stages: dict[str, torch.Tensor], fx: dict[str, np.ndarray], meta: dict | None,
                      prefix: str = "") -> dict[str, tuple[float, float]]:
    """``name -> (max |ours - ref|, tolerance)`` for every stage of ``stages`` whose ``prefix + name`` the
    fixture holds. Without ``meta`` (a reference that is not the fixture) the tolerance is
    ``1e-5 * max|ref|``, the rule's floor. Raises ``ValueError`` when an element count differs."""
    out = {}
    for key, value in stages.items():
        name = prefix + key
        if name not in fx:
            continue
        ref = fx[name]
        ours = value.detach().cpu().double().numpy()
        if ours.size != ref.size:
            raise ValueError(f"{name}: {tuple(value.shape)}, the reference's {ref.shape}")
        ours = ours.reshape(ref.shape)
        thr = (meta["keys"][key].get("max_abs_diff_threads2") or 0.0) if meta is not None else 0.0
        out[name] = (float(np.abs(ours - ref).max()), 10 * max(thr, 1e-6 * float(np.abs(ref).max())))
    return out


def failures(errors: dict[str, tuple[float, float]]) -> list[str]:
    """One line per stage of :func:`igev_stage_errors` over its tolerance (NaN counts as over)."""
    return [f"{name}: max|a-b| {diff:.3g} > {tol:.3g}" for name, (diff, tol) in errors.items() if not diff <= tol]
