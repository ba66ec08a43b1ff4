"""Issue 4: stereo checkpoints, the converter's validation, padding, configs and the two commands."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mocha_mvs.api import load_model, save_model
from mocha_mvs.checkpoints import read_checkpoint, save_checkpoint
from mocha_mvs.cli import main
from mocha_mvs.config import config_to_dict, load_config
from mocha_mvs.convert import convert_official, detect_variant, map_official_key
from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.pfm import read_pfm
from mocha_mvs.stereo import MochaStereo, StereoConfig, official_disp_warp, pad_to_multiple, unpad

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
KEYS = SHARED / "reference" / "mocha_stereo"
CONES = SHARED / "data" / "middlebury_v2_4pairs" / "cones"
TINY = ROOT / "configs" / "stereo" / "tiny_cpu.yaml"


def _official_keys(variant: str) -> list[tuple[str, tuple[int, ...]]]:
    out = []
    for line in (KEYS / f"keys_{variant}.tsv").read_text().splitlines():
        name, _, shape = line.partition("\t")
        out.append((name, tuple(int(s) for s in shape.split(",") if s)))
    return out


def _official_state(variant: str, device: str = "cpu") -> dict[str, torch.Tensor]:
    """Official-format state dict with cheap values (the fixture test checks real values); ``device="meta"``
    gives shape-only tensors for the key/shape validation tests."""
    return {"module." + n: torch.zeros(s, dtype=torch.int64 if n.endswith("num_batches_tracked") else torch.float32,
                                       device=device)
            for n, s in _official_keys(variant)}


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    model = MochaStereo(load_config(StereoConfig, TINY)).eval()
    for m in model.modules():  # non-trivial BN statistics so a lost buffer would show
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.normal_(0, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    return model


def _pair(h: int, w: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, h, w, generator=g) * 255, torch.rand(1, 3, h, w, generator=g) * 255


# --- configs -------------------------------------------------------------------------------------------------


def test_official_configs_differ_only_in_the_variant():
    v11 = load_config(StereoConfig, ROOT / "configs/stereo/official_v1_1.yaml")
    v10 = load_config(StereoConfig, ROOT / "configs/stereo/official_v1_0.yaml")
    assert v11 == StereoConfig() and v10 == StereoConfig(mca_variant="v1.0")


def test_config_unknown_key_and_bad_value(tmp_path):
    with pytest.raises(MochaFormatError, match="unknown key 'itres'"):
        load_config(StereoConfig, TINY, ["itres=3"])
    with pytest.raises(MochaFormatError, match="mca_variant: expected one of"):
        load_config(StereoConfig, TINY, ["mca_variant=v2"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("iters: many\n")
    with pytest.raises(MochaFormatError, match="bad.yaml: iters: expected an integer"):
        load_config(StereoConfig, bad)
    cfg = load_config(StereoConfig, TINY, ["iters=5", "hidden_dims=[16,16,16]", "cell_aliasing=false"])
    assert (cfg.iters, cfg.hidden_dims, cfg.cell_aliasing) == (5, (16, 16, 16), False)


# --- padding -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("h,w", [(37, 53), (64, 96), (33, 31), (1, 65)])
def test_pad_unpad_roundtrip(h, w):
    x = torch.randn(2, 3, h, w)
    padded, pads = pad_to_multiple(x)
    assert padded.shape[2] % 32 == 0 and padded.shape[3] % 32 == 0
    left, right, top, bottom = pads
    assert 0 <= right - left <= 1 and 0 <= bottom - top <= 1
    assert torch.equal(unpad(padded, pads), x)
    assert torch.equal(padded[..., top:top + h, 0], x[..., 0])  # replicate padding on the left


def test_model_unpads_odd_sizes_exactly(tiny):
    left, right = _pair(45, 70)
    with torch.no_grad():
        out = tiny(left, right).estimate
        lp, pads = pad_to_multiple(left)
        rp, _ = pad_to_multiple(right)
        ref = unpad(tiny(lp, rp).estimate, pads)
    assert out.shape == (1, 1, 45, 70)
    torch.testing.assert_close(out, ref, rtol=0, atol=0)


def test_official_warp_convention():
    """REMP's warp: normalised by W-1 but sampled with align_corners=False, border padding."""
    h, w = 4, 9
    img = torch.arange(w, dtype=torch.float64).view(1, 1, 1, w).expand(1, 1, h, w).contiguous()
    disp = torch.full((1, 1, h, w), 2.0, dtype=torch.float64)
    out = official_disp_warp(img, disp)[0, 0, 0]
    x = (torch.arange(w, dtype=torch.float64) - 2.0) * w / (w - 1) - 0.5
    torch.testing.assert_close(out, x.clamp(0, w - 1))


# --- checkpoints ---------------------------------------------------------------------------------------------


def test_save_strict_reload_same_output(tiny, tmp_path):
    path = tmp_path / "tiny.safetensors"
    save_model(path, tiny, source="test")
    state, head, cfg, meta = read_checkpoint(path)
    assert head == "mocha_stereo" and cfg == config_to_dict(tiny.config) and meta["mocha.format"] == "1"
    model = load_model(path)
    assert model.config == tiny.config and not model.training
    left, right = _pair(64, 96, seed=3)
    with torch.no_grad():
        torch.testing.assert_close(model(left, right).estimate, tiny(left, right).estimate, rtol=0, atol=0)
    model_more = load_model(path, overrides=["iters=3"])
    assert model_more.config.iters == 3


def test_strict_load_rejects_wrong_keys_and_shapes(tiny, tmp_path):
    state = tiny.state_dict()
    cfg = config_to_dict(tiny.config)
    missing = {k: v for k, v in state.items() if k != "REMP.final_conv.weight"}
    save_checkpoint(tmp_path / "missing.safetensors", missing, "mocha_stereo", cfg)
    with pytest.raises(MochaFormatError, match="missing tensor 'REMP.final_conv.weight'"):
        load_model(tmp_path / "missing.safetensors")
    extra = dict(state, **{"head.bogus": torch.zeros(1)})
    save_checkpoint(tmp_path / "extra.safetensors", extra, "mocha_stereo", cfg)
    with pytest.raises(MochaFormatError, match="unexpected tensor 'head.bogus'"):
        load_model(tmp_path / "extra.safetensors")
    wrong = dict(state, **{"classifier.weight": torch.zeros(1, 2, 3, 3, 3)})
    save_checkpoint(tmp_path / "wrong.safetensors", wrong, "mocha_stereo", cfg)
    with pytest.raises(MochaFormatError, match="'classifier.weight' has shape"):
        load_model(tmp_path / "wrong.safetensors")
    # num_batches_tracked is on the allow-list of ignorable keys.
    lean = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    save_checkpoint(tmp_path / "lean.safetensors", lean, "mocha_stereo", cfg)
    load_model(tmp_path / "lean.safetensors")


def test_checkpoint_of_another_head(tiny, tmp_path, capsys):
    path = tmp_path / "mvs.safetensors"
    save_checkpoint(path, tiny.state_dict(), "mocha_mvs", {"head": "mocha_mvs"})
    with pytest.raises(MochaFormatError, match="is a 'mocha_mvs' checkpoint, expected 'mocha_stereo'"):
        load_model(path, expect_head="mocha_stereo")
    rc = main(["stereo", "--weights", str(path), str(CONES / "im2.png"), str(CONES / "im6.png"),
               "--out", str(tmp_path / "d.pfm")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "mocha_mvs" in err
    assert not (tmp_path / "d.pfm").exists()


# --- converter -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", ["v1_0", "v1_1"])
def test_converter_maps_every_official_key(variant):
    state = _official_state(variant, "meta")
    assert detect_variant({k[7:]: v for k, v in state.items()}) == variant.replace("_", ".")
    config, converted = convert_official(state)
    with torch.device("meta"):
        reference = MochaStereo(config).state_dict()
    assert set(converted) == set(reference)
    dropped = [n for n, _ in _official_keys(variant) if map_official_key(n) is None]
    assert len(dropped) == len(state) - len(converted)
    assert all(n.startswith(("cost_agg.conv1_up.bn", "update_block.lstm04.m", "update_block.lstm08.m",
                             "mccv.sw_4x", "mccv.Conv3d_layer_4x", "cnet.layer")) for n in dropped)


def test_converter_rejects_bad_state_dicts():
    base = _official_state("v1_1", "meta")
    no_key = {k: v for k, v in base.items() if k != "module.REMP.final_conv.bias"}
    with pytest.raises(MochaFormatError, match="missing 1 tensors"):
        convert_official(no_key, "x.pth")
    extra = dict(base, **{"module.REMP.extra.weight": torch.zeros(1, device="meta")})
    with pytest.raises(MochaFormatError, match="unexpected key 'REMP.extra.weight'"):
        convert_official(extra, "x.pth")
    shape = dict(base, **{"module.desc.weight": torch.zeros(96, 96, 3, 3, device="meta")})
    with pytest.raises(MochaFormatError, match="'desc.weight' has shape"):
        convert_official(shape, "x.pth")
    mixed = dict(base, **{"module.mccv.sw_16x.weight": torch.zeros(4, 448, 3, 3, device="meta")})
    with pytest.raises(MochaFormatError, match="sw_8x/sw_16x take 384/448"):
        convert_official(mixed, "x.pth")
    with pytest.raises(MochaFormatError, match="not a MoCha-Stereo checkpoint"):
        convert_official({"conv1.weight": torch.zeros(1)}, "x.pth")


def test_convert_cli_then_load_without_flags(tmp_path, capsys):
    state = _official_state("v1_0")
    g = torch.Generator().manual_seed(0)
    probe = {"module.mccv.sw_8x.weight": ("mccv.sw.8x.weight",),
             "module.feature.block3.1.0.conv_pw.weight": ("feature.backbone.blocks.4.0.conv_pw.weight",),
             "module.cnet.layer2.0.downsample.1.running_var": ("cnet.layer2.0.downsample.1.running_var",),
             "module.spx_2_gru.conv1.conv.weight": ("upsampler.conv2x.conv1.conv.weight",)}
    for k in probe:
        state[k] = torch.rand(state[k].shape, generator=g) + 0.5
    src = tmp_path / "mocha-stereo.pth"
    torch.save(state, src)
    out = tmp_path / "converted.safetensors"
    assert main(["convert", "--from", "mocha-stereo", str(src), str(out)]) == 0
    assert "v1.0" in capsys.readouterr().out
    model = load_model(out)
    assert model.config.mca_variant == "v1.0"
    ours = model.state_dict()
    for k, (name,) in probe.items():
        assert torch.equal(ours[name], state[k]), name
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a pickle")
    assert main(["convert", "--from", "mocha-stereo", str(bad), str(tmp_path / "o.safetensors")]) == 2
    assert "weights-only" in capsys.readouterr().err


# --- the stereo command --------------------------------------------------------------------------------------


def test_stereo_command_on_cones(tiny, tmp_path, capsys):
    ckpt = tmp_path / "tiny.safetensors"
    save_model(ckpt, tiny)
    out, png = tmp_path / "cones.pfm", tmp_path / "cones.png"
    rc = main(["stereo", "--weights", str(ckpt), str(CONES / "im2.png"), str(CONES / "im6.png"),
               "--out", str(out), "--png", str(png), "--iters", "2"])
    assert rc == 0, capsys.readouterr().err
    disp = read_pfm(out)
    assert disp.shape == (375, 450) and np.isfinite(disp).all()
    from mocha_mvs.io.images import read_image

    assert read_image(png).shape == (375, 450, 3)


def test_run_stereo_on_arrays_gives_what_the_model_gives(tiny):
    from mocha_mvs.inference import run_stereo

    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 256, (40, 70, 3), dtype=np.uint8) for _ in range(2))
    res = run_stereo(tiny, left, right, iters=2)
    with torch.inference_mode():
        expect = tiny(torch.from_numpy(left).permute(2, 0, 1)[None].float(),
                      torch.from_numpy(right).permute(2, 0, 1)[None].float(), iters=2).estimate[0, 0].numpy()
    np.testing.assert_array_equal(res.disparity, expect)
    assert res.iters == 2 and res.seconds > 0
    assert run_stereo(tiny, left, right).iters == tiny.config.iters
    with pytest.raises(MochaInputError, match="left is 70x40 but right is 70x39"):
        run_stereo(tiny, left, right[:39])


def test_stereo_command_rejects_pairs_of_different_sizes(tiny, tmp_path, capsys):
    from mocha_mvs.io.images import read_image, write_image

    ckpt = tmp_path / "tiny.safetensors"
    save_model(ckpt, tiny)
    small = tmp_path / "small.png"
    write_image(small, read_image(CONES / "im6.png")[:300])
    rc = main(["stereo", "--weights", str(ckpt), str(CONES / "im2.png"), str(small), "--out", str(tmp_path / "d.pfm")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "450x375" in err and "450x300" in err
    with pytest.raises(MochaInputError, match="one size"):
        tiny(torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 64))
