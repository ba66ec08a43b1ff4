"""Renamed config fields and options keep working under their old names (``RENAMED`` of a config
class): in YAML files, ``key=value`` overrides, a training config's model overrides, the configs
embedded in checkpoints (the bundled weights were saved before the renames), and the ``mocha mvs``
option ``--num-depths``. Giving both names is an error."""

from __future__ import annotations

from pathlib import Path

import pytest

from mocha_mvs.config import apply_overrides, config_from_dict, config_to_dict, load_config
from mocha_mvs.data.dtu import DTUTrainLayout
from mocha_mvs.engine.config import TrainConfig
from mocha_mvs.errors import MochaFormatError
from mocha_mvs.mvs import MVSConfig

REPO = Path(__file__).resolve().parents[1]


def test_old_mvs_key_camp_loads_as_camp_volume(tmp_path):
    path = tmp_path / "old.yaml"
    path.write_text("backbone: small\ncamp: true\n")
    assert load_config(MVSConfig, path).camp_volume is True
    assert apply_overrides(MVSConfig, MVSConfig(), ["camp=true"]).camp_volume is True
    assert "camp" not in config_to_dict(MVSConfig())  # saved under today's name only
    path.write_text("camp: true\ncamp_volume: false\n")
    with pytest.raises(MochaFormatError, match="'camp' is the old name of 'camp_volume'"):
        load_config(MVSConfig, path)


def test_bundled_weights_embed_the_old_key_and_load():
    from mocha_mvs.api import load_model
    from mocha_mvs.checkpoints import read_checkpoint
    from mocha_mvs.zoo import weights_path

    _, _, embedded, _ = read_checkpoint(weights_path("mvs-tiny-synth"))
    assert embedded["camp"] is True and "camp_volume" not in embedded
    assert load_model("mvs-tiny-synth").config.camp_volume is True


def test_old_layout_key_num_depths_loads_as_cam_num_planes(tmp_path):
    assert config_from_dict(DTUTrainLayout, {"num_depths": 96}).cam_num_planes == 96
    cfg = apply_overrides(TrainConfig, TrainConfig(), ["data.layout.num_depths=96"])
    assert cfg.data.layout.cam_num_planes == 96
    path = tmp_path / "train.yaml"
    path.write_text("data:\n  layout:\n    num_depths: 128\n")
    assert load_config(TrainConfig, path).data.layout.cam_num_planes == 128


def test_training_model_overrides_take_the_old_key():
    from mocha_mvs.engine.tasks import make_task

    cfg = load_config(TrainConfig, None, ["head=mocha_mvs", "model.camp=false"])
    task = make_task(cfg, str(REPO / "configs" / "mvs" / "tiny_cpu.yaml"))  # camp_volume: true in the file
    assert task.model_config.camp_volume is False
    assert "camp" not in task.resolved_model_dict()


def test_mocha_mvs_takes_the_old_option_name():
    from mocha_mvs.cli import build_parser

    parser = build_parser()
    base = ["mvs", "--weights", "w", "--scan-dir", "s", "--out", "o"]
    assert parser.parse_args([*base, "--num-depths", "96"]).cam_num_planes == 96
    assert parser.parse_args([*base, "--cam-planes", "64"]).cam_num_planes == 64
    assert parser.parse_args(base).cam_num_planes is None  # run_mvs: MVSNet's 192
