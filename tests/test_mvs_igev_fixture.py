"""Issue 7: the IGEV-MVS-equivalent MoCha-MVS configuration against ../shared/reference/igev_mvs.

The path is the one a user takes: recipe weights in the official format (``module.`` prefix, as
``train_mvs.py`` saves them) -> ``convert_igev_mvs`` -> a mocha checkpoint -> ``load_model`` (no
architecture flags) -> forward on the fixture's 5 real DTU views. Every recorded stage is compared with
the fixture README's tolerance ``10 * max(max_abs_diff_threads2, 1e-6 * max|ref|)``, for the timm >= 0.6
network (all keys) and the timm 0.5.4 one (the ``timm054/*`` keys).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mocha_mvs.api import load_model, save_model
from mocha_mvs.cli import main
from mocha_mvs.convert_igev_mvs import convert_igev_mvs
from mocha_mvs.errors import MochaFormatError
from mocha_mvs.testing import fixtures as ref

REF = Path(__file__).resolve().parents[1].parent / "shared" / "reference"
pytestmark = pytest.mark.usefixtures("no_tf32")


@pytest.fixture(scope="module")
def fixture():
    return ref.igev_fixture(REF)


@pytest.fixture(scope="module")
def official_state():
    return ref.official_state(REF, "igev_mvs/keys.tsv")


def _model(official_state, tmp_path, timm_stem_act: bool):
    config, model = ref.igev_model(official_state, timm_stem_act=timm_stem_act, iters=4)
    path = tmp_path / f"igev_mvs_{timm_stem_act}.safetensors"
    save_model(path, model, source="test")
    loaded = load_model(path, expect_head="mocha_mvs")
    assert loaded.config.timm_stem_act is timm_stem_act
    assert loaded.config == config
    return loaded


def _compare(rec: dict, fx: dict, meta: dict, prefix: str = "") -> list[str]:
    errors = ref.igev_stage_errors(rec, fx, meta, prefix)
    assert errors, "no recorded stage is in the fixture"
    return ref.failures(errors)


def test_igev_mvs_every_stage_timm_0_6(fixture, official_state, tmp_path):
    fx, meta = fixture
    torch.manual_seed(0)
    model = _model(official_state, tmp_path, timm_stem_act=True)
    rec, out = ref.run_igev(model, ref.igev_inputs(fx), iters=4)
    fixture_keys = {k for k in fx if not k.startswith(("input/", "timm054/", "out_iters1/"))}
    assert fixture_keys <= set(rec), f"stages not recorded: {sorted(fixture_keys - set(rec))}"
    assert _compare(rec, fx, meta) == []
    # IGEV-MVS's output is exactly its index / 63 converted with the float64 range.
    assert torch.isfinite(out.confidence).all() and (out.confidence >= 0).all()
    assert (out.confidence <= 1).all()


def test_igev_mvs_test_mode_one_iteration(fixture, official_state, tmp_path):
    fx, meta = fixture
    model = _model(official_state, tmp_path, timm_stem_act=True)
    rec, _ = ref.run_igev(model, ref.igev_inputs(fx), iters=1, record=False)
    assert _compare(rec, fx, meta) == []


def test_igev_mvs_timm_0_5_4(fixture, official_state, tmp_path):
    fx, meta = fixture
    model = _model(official_state, tmp_path, timm_stem_act=False)
    rec, out = ref.run_igev(model, ref.igev_inputs(fx), iters=4)
    timm_keys = [k[len("timm054/"):] for k in fx if k.startswith("timm054/") and "out_iters1" not in k]
    assert set(timm_keys) <= set(rec)
    assert _compare({k: rec[k] for k in timm_keys}, fx, meta, prefix="timm054/") == []
    # The two timm networks really differ (the README: up to 0.11 mm); the test is not vacuous.
    assert float(np.abs(fx["timm054/out_iters4/depth"] - fx["out_iters4/depth"]).max()) > 1e-2


def test_converter_rejects_bad_state(official_state):
    state = dict(official_state)
    state.pop("module.update_block.gru04.convz.weight")
    with pytest.raises(MochaFormatError, match="missing"):
        convert_igev_mvs(state, "x.pth")
    state = dict(official_state)
    state["module.feature.block9.0.0.conv_pw.weight"] = torch.zeros(1)
    with pytest.raises(MochaFormatError, match="unexpected"):
        convert_igev_mvs(state, "x.pth")
    state = dict(official_state)
    state["module.desc.weight"] = torch.zeros(48, 48, 3, 3)
    with pytest.raises(MochaFormatError, match="shape"):
        convert_igev_mvs(state, "x.pth")
    with pytest.raises(MochaFormatError, match="not an IGEV-MVS"):
        convert_igev_mvs({"a.weight": torch.zeros(1)}, "x.pth")
    # The official keys without the DataParallel prefix convert as well.
    config, converted = convert_igev_mvs({k[len("module."):]: v for k, v in official_state.items()}, "x.pth")
    assert len(converted) == len(official_state) - 5  # the 5 entries of the never-applied conv1_up BatchNorm


def test_mocha_convert_command(official_state, tmp_path, capsys):
    src = tmp_path / "dtu.ckpt"
    torch.save({"model": official_state}, src)
    out = tmp_path / "igev.safetensors"
    assert main(["convert", "--from", "igev-mvs", "--timm", "0.5.4", str(src), str(out)]) == 0
    model = load_model(out)
    assert model.config.head == "mocha_mvs" and model.config.timm_stem_act is False and model.config.iters == 32
    assert not (model.config.mca or model.config.camp_volume or model.config.remp) and model.config.update == "gru"
    assert "IGEV-MVS" in capsys.readouterr().out
    assert main(["convert", "--from", "igev-mvs", str(tmp_path / "missing.ckpt"), str(out)]) == 2
