"""Issue 4: MoCha-Stereo equals the official code on the recorded V1.0 and V1.1 fixtures.

Path under test: the deterministic recipe builds an official-format state dict (with DataParallel's
``module.`` prefix) -> our converter -> our model -> every recorded stage compared with the official
tensors, at the tolerances of ``../shared/reference/mocha_stereo/README.md``. The model runs once per
variant and per iteration count (module-scoped fixture).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mocha_mvs.testing.fixtures import (
    STEREO_TOLERANCES,
    run_stereo,
    stage_error,
    stereo_fixture,
    stereo_inputs,
    stereo_model,
)

REF = Path(__file__).resolve().parents[1].parent / "shared" / "reference"
pytestmark = pytest.mark.usefixtures("no_tf32")


@pytest.fixture(scope="module", params=["v1_1", "v1_0"])
def run(request, no_tf32):
    variant = request.param
    config, model = stereo_model(REF, variant)
    fx = stereo_fixture(REF, variant)
    ours = run_stereo(model, *stereo_inputs(fx))
    return variant, config, ours, fx


def test_variant_detected(run):
    variant, config, _, _ = run
    assert config.mca_variant == variant.replace("_", ".")


@pytest.mark.parametrize("key", sorted(STEREO_TOLERANCES))
def test_stage_matches_official(run, key):
    _, _, ours, ref = run
    err = stage_error(ours, ref, key)
    assert err <= STEREO_TOLERANCES[key], f"{key}: max |diff| {err:.3g} > {STEREO_TOLERANCES[key]:.0e}"


def test_output_is_final(run):
    _, _, ours, _ = run
    np.testing.assert_array_equal(ours["output"], ours["final"])


def test_tolerances_separate_the_variants(run):
    """The other variant's MCA output must fail our tolerance, so a swapped variant cannot pass."""
    variant, _, ours, _ = run
    other = stereo_fixture(REF, "v1_0" if variant == "v1_1" else "v1_1")
    assert np.abs(ours["mca_1"] - other["mca_1"]).max() > 100 * STEREO_TOLERANCES["mca_1"]
    assert np.abs(ours["geo_G"] - other["geo_G"]).max() > 100 * STEREO_TOLERANCES["geo_G"]
