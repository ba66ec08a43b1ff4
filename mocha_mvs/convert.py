"""Official MoCha-Stereo state dicts (V1.0 and V1.1) -> this project's :class:`MochaStereo`.

Steps: strip ``module.`` (DataParallel); detect the variant from the ``mccv.sw_*`` input channels
(V1.1 concatenates left and right, so 2C; V1.0 has C); rename every key with the explicit map below;
drop the tensors that have no effect (listed, with the reason); then check that the result has
exactly the keys of the model built from the detected config, each with the right shape. Anything
else (an unknown key, a missing key, a wrong shape) is an error naming the key.
"""

from __future__ import annotations

import re

import torch

from mocha_mvs.config import resolve_iters
from mocha_mvs.errors import MochaFormatError
from mocha_mvs.stereo import MochaStereo, StereoConfig

__all__ = ["detect_variant", "map_official_key", "convert_official", "DEAD_KEY_PATTERNS", "BACKBONE_STAGE"]

# feature.block{K}.{j} -> timm blocks.{S} (block3 wraps timm stages 3 and 4).
BACKBONE_STAGE = {(0, 0): 0, (1, 0): 1, (2, 0): 2, (3, 0): 3, (3, 1): 4, (4, 0): 5}

# Official tensors with no effect on any output, and why. Matched against the de-prefixed name.
DEAD_KEY_PATTERNS: tuple[tuple[str, str], ...] = (
    (r"^cost_agg\.conv1_up\.bn\.", "the hourglass's last deconv has bn=False; its BatchNorm is never applied"),
    (r"^update_block\.lstm0[48]\.m\.", "the Mogrifier only runs at 1/16 (input width == hidden width)"),
    (r"^mccv\.(sw_4x|Conv3d_layer_4x)\.", "the 1/4 MCA output is never read by the hourglass"),
    (r"^cnet\.layer[2-5]\.0\.norm3\.", "alias of downsample.1 (the same module); the official strict load keeps the "
                                      "downsample.1 values"),
)

#: Official IGEV-style names -> ours, for the parts both official codes share (MoCha-Stereo and
#: IGEV-MVS descend from IGEV): backbone stem, matching features, the two upsamplers.
IGEV_RENAMES: tuple[tuple[str, str], ...] = (
    (r"^feature\.conv_stem\.", "feature.backbone.conv_stem."),
    (r"^feature\.bn1\.", "feature.backbone.bn1."),
    (r"^conv\.", "match.conv."),
    (r"^desc\.", "match.desc."),
    (r"^spx_2_gru\.", "upsampler.conv2x."),
    (r"^spx_gru\.", "upsampler.head."),
    (r"^spx_2\.", "init_upsampler.conv2x."),
    (r"^spx\.", "init_upsampler.head."),
)

_RENAMES: tuple[tuple[str, str], ...] = IGEV_RENAMES + (
    (r"^mccv\.sw_(8x|16x)\.", r"mccv.sw.\1."),
    (r"^mccv\.Conv3d_layer_(8x|16x)\.", r"mccv.camp.\1."),
)

_BLOCK = re.compile(r"^feature\.block(\d+)\.(\d+)\.(\d+)\.(.*)$")


def strip_prefix(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Remove a DataParallel ``module.`` prefix (all keys or none)."""
    if state and all(k.startswith("module.") for k in state):
        return {k[len("module."):]: v for k, v in state.items()}
    return dict(state)


def detect_variant(state: dict[str, torch.Tensor], source: str = "<state dict>") -> str:
    """``"v1.1"`` if ``mccv.sw_8x``/``sw_16x`` take 2C input channels (384/896), ``"v1.0"`` for C (192/448)."""
    try:
        c8 = state["mccv.sw_8x.weight"].shape[1]
        c16 = state["mccv.sw_16x.weight"].shape[1]
    except KeyError as e:
        raise MochaFormatError(source, f"not a MoCha-Stereo checkpoint: no {e.args[0]!r}") from None
    f8 = state.get("feature.deconv16_8.conv2.conv.weight")
    f16 = state.get("feature.deconv32_16.conv2.conv.weight")
    if f8 is None or f16 is None:
        raise MochaFormatError(source, "not a MoCha-Stereo checkpoint: no feature decoder weights")
    n8, n16 = f8.shape[0], f16.shape[0]
    if (c8, c16) == (2 * n8, 2 * n16):
        return "v1.1"
    if (c8, c16) == (n8, n16):
        return "v1.0"
    raise MochaFormatError(source, f"mccv.sw_8x/sw_16x take {c8}/{c16} channels; expected {2 * n8}/{2 * n16} "
                                   f"(V1.1) or {n8}/{n16} (V1.0)")


def map_feature_key(name: str, dead_patterns, renames) -> str | None:
    """Our name for an official (de-prefixed) key of an IGEV-style ``Feature`` network.

    Both official codes group their timm backbone as ``feature.block{k}.{j}.{i}``; ``dead_patterns``
    (regex, why) name tensors dropped on purpose (None), ``renames`` (regex, replacement) the rest.
    """
    for pattern, _ in dead_patterns:
        if re.match(pattern, name):
            return None
    m = _BLOCK.match(name)
    if m:
        k, j, i, rest = int(m[1]), int(m[2]), m[3], m[4]
        if (k, j) not in BACKBONE_STAGE:
            return f"<unknown backbone block {name}>"
        return f"feature.backbone.blocks.{BACKBONE_STAGE[(k, j)]}.{i}.{rest}"
    for pattern, repl in renames:
        if re.match(pattern, name):
            return re.sub(pattern, repl, name, count=1)
    return name


def map_official_key(name: str) -> str | None:
    """Our name for an official MoCha-Stereo (de-prefixed) key, or None if it is a known dead tensor."""
    return map_feature_key(name, DEAD_KEY_PATTERNS, _RENAMES)


def convert_official(state: dict[str, torch.Tensor], source: str = "<state dict>", iters: int | None = None):
    """Convert an official state dict; ``iters`` is stored in the config (default: :class:`StereoConfig`'s).

    Returns:
        ``(config, state_dict)``: the resolved :class:`StereoConfig` and our state dict, validated
        key-by-key and shape-by-shape against a model built from that config.
    """
    state = strip_prefix(state)
    variant = detect_variant(state, source)
    config = StereoConfig(mca_variant=variant, iters=resolve_iters(StereoConfig, iters))
    with torch.device("meta"):
        reference = MochaStereo(config).state_dict()
    out = remap_and_validate(state, reference, map_official_key, source, f"MoCha-Stereo {variant}")
    return config, out


def remap_and_validate(state: dict, reference: dict, key_map, source: str, what: str) -> dict[str, torch.Tensor]:
    """Rename official tensors with ``key_map`` (None = drop on purpose) and check them against ``reference``.

    Every kept key must exist in our model with the same shape, and every tensor of our model must be
    provided: a converted checkpoint is complete or the conversion fails, naming the first problem.
    """
    out: dict[str, torch.Tensor] = {}
    for name, tensor in state.items():
        if not isinstance(tensor, torch.Tensor):
            raise MochaFormatError(source, f"entry {name!r} is not a tensor")
        ours = key_map(name)
        if ours is None:
            continue
        if ours not in reference:
            raise MochaFormatError(source, f"unexpected key {name!r} for {what}")
        if tuple(tensor.shape) != tuple(reference[ours].shape):
            raise MochaFormatError(source, f"{name!r} has shape {tuple(tensor.shape)}, expected "
                                           f"{tuple(reference[ours].shape)} for {what}")
        out[ours] = tensor.detach().clone().contiguous()
    missing = [k for k in reference if k not in out]
    if missing:
        raise MochaFormatError(source, f"missing {len(missing)} tensors for {what}, e.g. {missing[0]!r}")
    return out
