"""``mocha export CHECKPOINT OUT.safetensors [--data-command CMD] [--allow-dirty]``: a training checkpoint's
weights with its training config and data command embedded (``mocha_mvs.export``)."""

from __future__ import annotations

import argparse

HELP = "export a training checkpoint's weights with its training config and data command embedded"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", help="a training checkpoint folder (OUT/checkpoints/best or step_*)")
    p.add_argument("output", help="the exported weights (.safetensors)")
    p.add_argument("--data-command", default="",
                   help="the command that made the training data (recorded as given, e.g. the mocha synth line)")
    p.add_argument("--allow-dirty", action="store_true",
                   help="export although the checkout has uncommitted changes (or the checkpoint records that "
                        "training had), and record them in the weights")


def run(args: argparse.Namespace) -> int:
    from mocha_mvs.export import export_checkpoint

    res = export_checkpoint(args.checkpoint, args.output, data_command=args.data_command,
                            allow_dirty=args.allow_dirty)
    state = {"false": "clean", "true": "DIRTY (allowed; the changes are recorded)",
             "unknown": "unknown (allowed)"}[res.metadata["mocha.export.git_dirty"]]
    print(f"{args.checkpoint}: {res.head}, step {res.step} -> {res.path}; training config and data command "
          f"embedded; trained at {res.metadata.get('mocha.git', 'unknown')[:12]} (dirty: {res.train_git_dirty}), "
          f"exported at {res.git.commit[:12]}, {state}")
    return 0
