"""``mocha convert --from mocha-stereo|igev-mvs OFFICIAL.pth OUT.safetensors``: official weights -> mocha checkpoint."""

from __future__ import annotations

import argparse

HELP = "convert an official checkpoint (MoCha-Stereo V1.0/V1.1 or IGEV-MVS .pth) to a mocha .safetensors checkpoint"

SOURCES = ("mocha-stereo", "igev-mvs")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--from", dest="source", required=True, choices=SOURCES, help="format of the input checkpoint")
    p.add_argument("input", help="official checkpoint (.pth, opened with torch.load(weights_only=True))")
    p.add_argument("output", help="output checkpoint (.safetensors with the resolved config embedded)")
    p.add_argument("--iters", type=int, default=None,
                   help="default update iterations stored in the config (MoCha-Stereo 16, IGEV-MVS 32)")
    p.add_argument("--timm", choices=("0.5.4", "0.6+"), default="0.6+",
                   help="igev-mvs only: the timm version whose MobileNetV2 the network is meant to reproduce "
                        "(0.6+: ReLU6 after the stem, 0.5.4: none; the weights cannot tell); recorded in the config")


def run(args: argparse.Namespace) -> int:
    from mocha_mvs.checkpoints import read_pth, save_checkpoint
    from mocha_mvs.config import config_to_dict
    from mocha_mvs.convert import convert_official
    from mocha_mvs.errors import MochaInputError

    if not args.output.endswith(".safetensors"):
        raise MochaInputError(f"{args.output}: the output must end in .safetensors")
    state = read_pth(args.input)
    if args.source == "igev-mvs":
        from mocha_mvs.convert_igev_mvs import convert_igev_mvs

        config, converted = convert_igev_mvs(state, args.input, timm_stem_act=args.timm == "0.6+", iters=args.iters)
        what = f"IGEV-MVS (timm {args.timm} stem)"
    else:
        config, converted = convert_official(state, args.input, iters=args.iters)
        what = f"MoCha-Stereo {config.mca_variant}"
    save_checkpoint(args.output, converted, config.head, config_to_dict(config), source=f"{args.source}:{args.input}")
    n = sum(t.numel() for k, t in converted.items() if not k.endswith("num_batches_tracked"))
    print(f"{args.input}: {what}, {len(state)} entries -> {len(converted)} tensors ({n:,} values) in {args.output}")
    return 0
