"""Official IGEV-MVS state dicts (``train_mvs.py``: ``{'model': DataParallel(model).state_dict()}``) ->
this project's :class:`~mocha_mvs.mvs.MochaMVS` with every motif switch off.

Steps: strip ``module.``; rename every key with the explicit map below (the backbone's timm blocks,
the descriptor head, the two convex upsamplers); drop the one tensor with no effect (listed, with the
reason); check that the result has exactly the keys of the model built from the IGEV-MVS config, each
with the right shape. Anything else (an unknown key, a missing key, a wrong shape) is an error
naming the key.

The weights cannot tell which timm version built the network (see ``mocha_core/backbones/mobilenetv2.py``):
the caller states it (``timm_stem_act``) and it is recorded in the converted checkpoint's config.
"""

from __future__ import annotations

import torch

from mocha_mvs.config import resolve_iters
from mocha_mvs.convert import IGEV_RENAMES, map_feature_key, remap_and_validate, strip_prefix
from mocha_mvs.errors import MochaFormatError
from mocha_mvs.mvs import MochaMVS, MVSConfig

__all__ = ["map_igev_mvs_key", "convert_igev_mvs", "DEAD_KEY_PATTERNS", "igev_mvs_config"]

DEAD_KEY_PATTERNS: tuple[tuple[str, str], ...] = (
    (r"^cost_agg\.conv1_up\.bn\.", "the hourglass's last deconv has bn=False; its BatchNorm is never applied"),
)



def igev_mvs_config(timm_stem_act: bool = True, iters: int | None = None) -> MVSConfig:
    """The IGEV-MVS-equivalent configuration (``configs/mvs/igev_mvs.yaml``); ``iters`` default: MVSConfig's."""
    return MVSConfig(timm_stem_act=timm_stem_act, iters=resolve_iters(MVSConfig, iters),
                     notes="converted from an official IGEV-MVS checkpoint")


def map_igev_mvs_key(name: str) -> str | None:
    """Our name for an official (de-prefixed) key, or None for a known dead tensor."""
    return map_feature_key(name, DEAD_KEY_PATTERNS, IGEV_RENAMES)


def convert_igev_mvs(state: dict[str, torch.Tensor], source: str = "<state dict>", timm_stem_act: bool = True,
                     iters: int | None = None) -> tuple[MVSConfig, dict[str, torch.Tensor]]:
    """Convert an official IGEV-MVS state dict.

    Args:
        state: official tensors (with or without ``module.``).
        timm_stem_act: the network as built by timm >= 0.6 (True) or 0.5.4 (False).
        iters: update iterations stored in the config (default: :class:`MVSConfig`'s, evaluate_mvs.py's 32).

    Returns:
        ``(config, state_dict)``, validated key by key and shape by shape against a model built from
        ``config``.
    """
    state = strip_prefix(state)
    if "pixel_view_weight.conv.1.weight" not in state or "conv_hidden_1.weight" not in state:
        raise MochaFormatError(source, "not an IGEV-MVS checkpoint: no pixel_view_weight / conv_hidden_1 weights")
    config = igev_mvs_config(timm_stem_act, iters)
    with torch.device("meta"):
        reference = MochaMVS(config).state_dict()
    out = remap_and_validate(state, reference, map_igev_mvs_key, source, "IGEV-MVS")
    return config, out
