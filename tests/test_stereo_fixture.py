"""Issue 4: MoCha-Stereo equals the official code on the recorded V1.0 and V1.1 fixtures.

Path under test: the deterministic recipe builds an official-format state dict (with DataParallel's
``module.`` prefix) -> our converter -> our model -> every recorded stage compared with the official
tensors, at the tolerances of ``../shared/reference/mocha_stereo/README.md``. The model runs once per
variant and per iteration count (module-scoped fixture).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from mocha_mvs.convert import convert_official
from mocha_mvs.heads import DictRecorder
from mocha_mvs.stereo import MochaStereo

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REF = SHARED / "reference" / "mocha_stereo"
pytestmark = pytest.mark.usefixtures("no_tf32")

# README "Suggested end-to-end absolute tolerances" (about 10x the measured thread/oneDNN/fp64 spread).
TOLERANCES = {
    "feat_left_cat0": 2e-4, "feat_left_1": 2e-4, "feat_left_2": 1e-4, "feat_left_3": 2e-5,
    "match_left": 2e-4, "match_right": 2e-4, "gwc_att": 1e-4,
    "mca_1": 5e-4, "mca_2": 1e-4, "geo_G": 5e-6, "d0": 1e-4, "geo_feat_it1": 5e-3,
    "disp_q_it1": 2e-4, "disp_q_it4": 2e-4, "disp_q_iters": 2e-4,
    "pre_remp": 5e-4, "remp_r": 2e-4, "final": 2e-4,
    "pre_remp_iters1": 5e-4, "final_iters1": 2e-4,
}


def _recipe():
    spec = importlib.util.spec_from_file_location("random_weights", SHARED / "reference" / "random_weights.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module", params=["v1_1", "v1_0"])
def run(request, no_tf32):
    variant = request.param
    rw = _recipe()
    official = rw.make_state_dict(rw.read_keys(str(REF / f"keys_{variant}.tsv")), seed=0, gain=1.0)
    official = {"module." + k: v for k, v in official.items()}
    config, state = convert_official(official, f"recipe {variant}")
    del official
    with torch.device("meta"):  # skip the random init of 97 M parameters that the load overwrites
        model = MochaStereo(config).eval()
    model.load_state_dict(state, strict=True, assign=True)
    del state
    fx = np.load(REF / f"fixture_{variant}.npz")
    left = torch.from_numpy(fx["left"])[None].float()
    right = torch.from_numpy(fx["right"])[None].float()
    recorder4, recorder1 = DictRecorder(), DictRecorder()
    with torch.no_grad():
        out4 = model(left, right, iters=4, recorder=recorder4).estimate
        model(left, right, iters=1, recorder=recorder1)
    rec4, rec1 = recorder4.values, recorder1.values
    ours = {k: v.numpy() for k, v in rec4.items()}
    ours["disp_q_it1"] = ours["disp_q_iters"][0]
    ours["disp_q_it4"] = ours["disp_q_iters"][3]
    ours["pre_remp_iters1"] = rec1["pre_remp"].numpy()
    ours["final_iters1"] = rec1["final"].numpy()
    ours["output"] = out4.numpy()
    return variant, config, ours, {k: fx[k] for k in fx.files}


def test_variant_detected(run):
    variant, config, _, _ = run
    assert config.mca_variant == variant.replace("_", ".")


@pytest.mark.parametrize("key", sorted(TOLERANCES))
def test_stage_matches_official(run, key):
    _, _, ours, ref = run
    assert ours[key].shape == ref[key].shape, key
    err = float(np.abs(ours[key].astype(np.float64) - ref[key].astype(np.float64)).max())
    assert err <= TOLERANCES[key], f"{key}: max |diff| {err:.3g} > {TOLERANCES[key]:.0e}"


def test_output_is_final(run):
    _, _, ours, _ = run
    np.testing.assert_array_equal(ours["output"], ours["final"])


def test_tolerances_separate_the_variants(run):
    """The other variant's MCA output must fail our tolerance, so a swapped variant cannot pass."""
    variant, _, ours, _ = run
    other = np.load(REF / f"fixture_{'v1_0' if variant == 'v1_1' else 'v1_1'}.npz")
    assert np.abs(ours["mca_1"] - other["mca_1"]).max() > 100 * TOLERANCES["mca_1"]
    assert np.abs(ours["geo_G"] - other["geo_G"]).max() > 100 * TOLERANCES["geo_G"]
