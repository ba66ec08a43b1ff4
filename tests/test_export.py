"""Issue 26: ``mocha export`` embeds the training config and the data command in the exported weights,
refuses a checkout with uncommitted changes unless ``--allow-dirty``, and records them when allowed.

The checkouts are temporary git repositories; the training checkpoints are written by the trainer's own
``save_training_checkpoint`` around the bundled stereo weights, so no training runs here.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from mocha_mvs import checkpoints as ckpts
from mocha_mvs import export as export_mod
from mocha_mvs.cli import main
from mocha_mvs.errors import MochaInputError
from mocha_mvs.export import export_checkpoint, training_record

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")

TRAIN_CONFIG = {"head": "mocha_stereo", "steps": 1500, "seed": 9, "data": {"root": "runs/zoo/synth_stereo"},
                "optim": {"lr": 0.0008}}
DATA_COMMAND = "mocha synth runs/zoo/synth_stereo --scans 100 --size 640x512 --seed 202 --stereo"


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@example.com", *args], cwd=repo,
                          check=True, capture_output=True, text=True).stdout.strip()


@pytest.fixture()
def repo(tmp_path) -> Path:
    r = tmp_path / "repo"
    (r / "configs").mkdir(parents=True)
    (r / "configs" / "recipe.yaml").write_text("steps: 1500\n")
    _git(r, "init", "-q")
    _git(r, "add", ".")
    _git(r, "commit", "-q", "-m", "recipe")
    return r


@pytest.fixture(scope="module")
def model():
    from mocha_mvs.api import load_model

    return load_model("stereo-tiny-synth")


CLEAN = ckpts.GitState("c" * 40, None, ())


def _training_checkpoint(out_dir: Path, model, step: int = 7, git: ckpts.GitState = CLEAN) -> Path:
    """``best/`` as the trainer writes it, from a checkout in the state ``git`` (the tests' own checkout
    is whatever it is: a clean clone in CI, edits in progress elsewhere)."""
    from mocha_mvs.engine.checkpoint import STATE_FORMAT, update_best

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ckpts, "git_state", lambda repo=None: git)
        return Path(update_best(out_dir, model, {"format": STATE_FORMAT, "step": step, "config": TRAIN_CONFIG}))


def _meta(path: Path) -> dict:
    return ckpts.read_checkpoint(path)[3]


def test_export_embeds_the_training_config_and_the_data_command(repo, model, tmp_path):
    folder = _training_checkpoint(tmp_path / "run", model)
    # The trainer's own file carries the architecture config only: that is what the export adds to.
    assert training_record(_meta(folder / "model.safetensors")) is None
    out = tmp_path / "w.safetensors"
    res = export_checkpoint(folder, out, data_command=DATA_COMMAND, repo=repo)
    meta = _meta(out)
    assert training_record(meta) == {"train_config": TRAIN_CONFIG, "train_step": 7, "data_command": DATA_COMMAND}
    assert meta["mocha.export.git"] == _git(repo, "rev-parse", "HEAD") == res.git.commit
    assert meta["mocha.export.git_dirty"] == "false" and "mocha.export.git_changes" not in meta
    # The trainer's provenance is kept as it was written, and the weights are the checkpoint's, bit for bit.
    src_state, head, config, src_meta = ckpts.read_checkpoint(folder / "model.safetensors")
    for key in ("mocha.git", "mocha.git_dirty", "mocha.source", "mocha.config", "mocha.head"):
        assert meta[key] == src_meta[key]
    state = ckpts.read_checkpoint(out)[0]
    assert state.keys() == src_state.keys() and all(torch.equal(state[k], src_state[k]) for k in state)
    from mocha_mvs.api import load_model

    assert load_model(str(out)).config.head == head == "mocha_stereo"


@pytest.mark.parametrize("change", ["tracked", "untracked"])
def test_a_dirty_checkout_is_refused_unless_allowed_and_then_recorded(repo, model, tmp_path, change):
    folder = _training_checkpoint(tmp_path / "run", model)
    if change == "tracked":  # what happened to stereo-tiny-synth: the recipe edited, not committed
        (repo / "configs" / "recipe.yaml").write_text("steps: 120\n")
        name = "configs/recipe.yaml"
    else:  # a new config nobody added is as uncommitted as an edit
        (repo / "configs" / "new.yaml").write_text("steps: 3\n")
        name = "configs/new.yaml"
    out = tmp_path / "w.safetensors"
    with pytest.raises(MochaInputError, match=f"uncommitted changes \\({name}\\).*--allow-dirty"):
        export_checkpoint(folder, out, repo=repo)
    assert not out.exists()
    export_checkpoint(folder, out, data_command=DATA_COMMAND, allow_dirty=True, repo=repo)
    meta = _meta(out)
    assert meta["mocha.export.git_dirty"] == "true"
    assert json.loads(meta["mocha.export.git_changes"]) == [name]
    assert training_record(meta)["train_config"] == TRAIN_CONFIG


def test_the_output_file_itself_does_not_make_the_checkout_dirty(repo, model, tmp_path):
    folder = _training_checkpoint(tmp_path / "run", model)
    out = repo / "weights" / "m.safetensors"
    out.parent.mkdir()
    export_checkpoint(folder, out, repo=repo)  # creates an untracked file in the checkout
    export_checkpoint(folder, out, repo=repo)  # ... which a re-export replaces
    _git(repo, "add", ".")
    _git(repo, "commit", "-q", "-m", "weights")
    _training_checkpoint(tmp_path / "run", model, step=9)
    export_checkpoint(folder, out, repo=repo)  # a tracked weights file, modified by this very export
    assert _meta(out)["mocha.export.git_dirty"] == "false" and _meta(out)["mocha.train_step"] == "9"
    (repo / "configs" / "recipe.yaml").write_text("steps: 2\n")
    with pytest.raises(MochaInputError, match="configs/recipe.yaml"):
        export_checkpoint(folder, out, repo=repo)


def test_a_checkpoint_trained_from_a_dirty_checkout_is_refused_unless_allowed(repo, model, tmp_path):
    dirty = ckpts.GitState("a" * 40, str(repo), ("configs/recipe.yaml",))
    folder = _training_checkpoint(tmp_path / "run", model, git=dirty)  # the save records the state it saw
    assert _meta(folder / "model.safetensors")["mocha.git"] == "a" * 40
    assert _meta(folder / "model.safetensors")["mocha.git_dirty"] == "true"
    out = tmp_path / "w.safetensors"
    with pytest.raises(MochaInputError, match="trained from a checkout with uncommitted changes"):
        export_checkpoint(folder, out, repo=repo)  # although the export's own checkout is clean
    res = export_checkpoint(folder, out, allow_dirty=True, repo=repo)
    assert res.train_git_dirty == "true" and _meta(out)["mocha.git"] == "a" * 40


def test_outside_a_git_checkout_the_state_is_unknown_and_refused_unless_allowed(model, tmp_path):
    plain = tmp_path / "plain"
    plain.mkdir()
    assert ckpts.git_state(plain).dirty == "unknown"
    folder = _training_checkpoint(tmp_path / "run", model)
    out = tmp_path / "w.safetensors"
    with pytest.raises(MochaInputError, match="not a git checkout"):
        export_checkpoint(folder, out, repo=plain)
    export_checkpoint(folder, out, allow_dirty=True, repo=plain)
    assert _meta(out)["mocha.export.git_dirty"] == "unknown" and _meta(out)["mocha.export.git"] == "unknown"


def test_git_state_lists_renames_once_and_paths_verbatim(repo):
    _git(repo, "mv", "configs/recipe.yaml", "configs/renamed recipe.yaml")
    (repo / "configs" / "untracked.yaml").write_text("x: 1\n")
    state = ckpts.git_state(repo)
    assert state.dirty == "true" and state.commit == _git(repo, "rev-parse", "HEAD")
    assert sorted(state.changes) == ["configs/renamed recipe.yaml", "configs/untracked.yaml"]
    _git(repo, "commit", "-q", "-am", "rename")
    (repo / "configs" / "untracked.yaml").unlink()
    assert ckpts.git_state(repo).dirty == "false"


def test_mocha_export_command_refuses_with_one_line_and_exports_with_allow_dirty(model, tmp_path, monkeypatch,
                                                                                  capsys):
    folder = _training_checkpoint(tmp_path / "run", model)
    dirty = ckpts.GitState("b" * 40, str(tmp_path), ("mocha_mvs/stereo.py",))
    monkeypatch.setattr(export_mod, "git_state", lambda repo=None: dirty)
    out = tmp_path / "w.safetensors"
    assert main(["export", str(folder), str(out), "--data-command", DATA_COMMAND]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "mocha_mvs/stereo.py" in err and "--allow-dirty" in err
    assert not out.exists()
    assert main(["export", str(folder), str(out), "--data-command", DATA_COMMAND, "--allow-dirty"]) == 0
    assert "DIRTY" in capsys.readouterr().out
    meta = _meta(out)
    assert meta["mocha.export.git"] == "b" * 40 and json.loads(meta["mocha.export.git_changes"]) == [
        "mocha_mvs/stereo.py"]
    assert training_record(meta)["data_command"] == DATA_COMMAND
    assert main(["export", str(folder), str(tmp_path / "w.pt"), "--allow-dirty"]) == 2


def test_the_bundled_files_carry_the_architecture_config_only_as_docs_training_says():
    # docs/TRAINING.md says what the files bundled before `mocha export` carry; this holds it to the files.
    from mocha_mvs import zoo

    for name in zoo.model_names():
        meta = _meta(zoo.weights_path(name))
        assert training_record(meta) is None and "mocha.config" in meta
    assert _meta(zoo.weights_path("stereo-tiny-synth"))["mocha.git"].startswith("07b637c")
