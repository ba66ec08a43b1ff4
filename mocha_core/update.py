"""Recurrent update operators at 1/4, 1/8, 1/16 of the image, the motion encoder and the heads.

* :class:`MultiLevelLSTMUpdate`: MoCha's 3-level ConvLSTM (from DLNR), Mogrifier at 1/16 only.
  Upstream passes one Python list as both the cell-state and the hidden-state list
  (``netC = net_list``), so after every level update the slot holds ``h'`` and each step gets
  ``c = h_prev``: the carried state is only h. ``cell_aliasing=True`` (default) reproduces that
  function, which the released weights were trained for; ``False`` is a textbook ConvLSTM with a
  separate cell state (initialised to the initial h, like upstream) for new training.
* :class:`MultiLevelGRUUpdate`: RAFT-Stereo/IGEV's 3-level ConvGRU (IGEV-MVS uses it).

:func:`build_update` picks one by name (the heads' ``update`` config field).

Level order everywhere: index 0 = 1/4, 1 = 1/8, 2 = 1/16; the update runs 1/16 -> 1/8 -> 1/4.

The gate convolutions that read the same input (the LSTM's four, the GRU's z and r) run as one
convolution over their stacked weights (``fuse_gates=True``, the default): the same arithmetic per
output channel, done in one wider GEMM, which is markedly faster on CPU. The parameters keep their
upstream names, so checkpoints are unchanged; ``fuse_gates=False`` is the plain one-conv-per-gate
reference that tests compare the fused path with.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["pool2x", "interp", "stacked_conv", "Mogrifier", "ConvLSTMCell", "ConvGRU", "BasicMotionEncoder", "DispHead",
           "MultiLevelLSTMUpdate", "MultiLevelGRUUpdate", "UPDATE_KINDS", "update_gates", "build_update"]


def pool2x(x: torch.Tensor) -> torch.Tensor:
    """3x3 average pool, stride 2, padding 1 (count_include_pad): ``B x C x H x W -> B x C x H/2 x W/2``."""
    return F.avg_pool2d(x, 3, stride=2, padding=1)


def interp(x: torch.Tensor, dest: torch.Tensor) -> torch.Tensor:
    """Bilinear resize of ``x`` to ``dest``'s H x W with align_corners=True (RAFT-Stereo's choice)."""
    return F.interpolate(x, dest.shape[2:], mode="bilinear", align_corners=True)


def stacked_conv(x: torch.Tensor, convs: list[nn.Conv2d], fused: bool = True) -> list[torch.Tensor]:
    """``[conv(x) for conv in convs]``, by default as one convolution over the stacked weights.

    The convs must agree on everything but their output channels (kernel, padding, stride, input
    channels). ``x``: ``B x C_in x H x W``; returns one ``B x C_out_k x H' x W'`` tensor per conv.
    ``fused=False`` runs each conv on its own (the reference).
    """
    if not fused:
        return [conv(x) for conv in convs]
    first = convs[0]
    weight = torch.cat([c.weight for c in convs])
    bias = torch.cat([c.bias for c in convs]) if first.bias is not None else None
    out = F.conv2d(x, weight, bias, first.stride, first.padding, first.dilation)
    return list(out.split([c.out_channels for c in convs], dim=1))


class Mogrifier(nn.Module):
    """Convolutional Mogrifier (Melis et al. 2020): alternately ``x <- 2 sigmoid(Q h) x`` (even steps)
    and ``h <- 2 sigmoid(R x) h`` (odd steps), ``iters`` steps. x, h: ``B x C x H x W``."""

    def __init__(self, dim: int, *, iters: int = 5, kernel_size: int = 3):
        super().__init__()
        self.iters = iters
        self.Q = nn.Conv2d(dim, dim, kernel_size, padding=kernel_size // 2)
        self.R = nn.Conv2d(dim, dim, kernel_size, padding=kernel_size // 2) if iters > 1 else None

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for t in range(self.iters):
            if t % 2 == 0:
                x = 2 * torch.sigmoid(self.Q(h)) * x
            else:
                h = 2 * torch.sigmoid(self.R(x)) * h
        return x, h


class ConvLSTMCell(nn.Module):
    """ConvLSTM cell with context biases: gates from ``hx = cat(h~, x)`` (h~ = mogrified h if enabled).

    ``forward(c, h, b_i, b_f, b_c, b_o, *xs)``: all ``B x hidden x H x W`` except the inputs ``xs``
    (concatenated to ``B x input_dim x H x W``). Returns ``(c', h')``. The Mogrifier runs only when it
    was built (``mogrifier=True``) and acts on h only inside the gates; ``c`` is used as given.
    """

    def __init__(self, *, hidden_dim: int, input_dim: int, kernel_size: int = 3, mogrifier: bool = False,
                 fuse_gates: bool = True):
        super().__init__()
        self.fuse_gates = fuse_gates
        ch = hidden_dim + input_dim
        p = kernel_size // 2
        self.conv_it = nn.Conv2d(ch, hidden_dim, kernel_size, padding=p)
        self.conv_c_t = nn.Conv2d(ch, hidden_dim, kernel_size, padding=p)
        self.conv_ft = nn.Conv2d(ch, hidden_dim, kernel_size, padding=p)
        self.conv_ot = nn.Conv2d(ch, hidden_dim, kernel_size, padding=p)
        if mogrifier:
            if input_dim != hidden_dim:
                raise ValueError("the Mogrifier needs input_dim == hidden_dim")
            self.m = Mogrifier(hidden_dim, iters=5, kernel_size=3)
        else:
            self.m = None

    def forward(self, c, h, b_i, b_f, b_c, b_o, *xs):
        x = torch.cat(xs, dim=1)
        if self.m is not None:
            x, h = self.m(x, h)
        hx = torch.cat([h, x], dim=1)
        pre_f, pre_i, pre_g, pre_o = stacked_conv(hx, [self.conv_ft, self.conv_it, self.conv_c_t, self.conv_ot],
                                                  self.fuse_gates)
        f = torch.sigmoid(pre_f + b_f)
        i = torch.sigmoid(pre_i + b_i)
        g = torch.tanh(pre_g + b_c)
        c_new = c * f + i * g
        o = torch.sigmoid(pre_o + b_o)
        return c_new, o * torch.tanh(c_new)


class ConvGRU(nn.Module):
    """ConvGRU with context biases (RAFT-Stereo): ``forward(h, c_z, c_r, c_q, *xs) -> h'``, ``B x hidden x H x W``."""

    def __init__(self, *, hidden_dim: int, input_dim: int, kernel_size: int = 3, fuse_gates: bool = True):
        super().__init__()
        self.fuse_gates = fuse_gates
        ch = hidden_dim + input_dim
        p = kernel_size // 2
        self.convz = nn.Conv2d(ch, hidden_dim, kernel_size, padding=p)
        self.convr = nn.Conv2d(ch, hidden_dim, kernel_size, padding=p)
        self.convq = nn.Conv2d(ch, hidden_dim, kernel_size, padding=p)

    def forward(self, h, cz, cr, cq, *xs):
        x = torch.cat(xs, dim=1)
        hx = torch.cat([h, x], dim=1)
        pre_z, pre_r = stacked_conv(hx, [self.convz, self.convr], self.fuse_gates)
        z = torch.sigmoid(pre_z + cz)
        r = torch.sigmoid(pre_r + cr)
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)) + cq)
        return (1 - z) * h + z * q


class BasicMotionEncoder(nn.Module):
    """Lookup features + current estimate -> ``out_dim`` motion features (the estimate is appended).

    ``forward(disp: B x 1 x H x W, corr: B x corr_channels x H x W) -> B x out_dim x H x W``.
    """

    def __init__(self, corr_channels: int, *, out_dim: int = 128):
        super().__init__()
        self.convc1 = nn.Conv2d(corr_channels, 64, 1, padding=0)
        self.convc2 = nn.Conv2d(64, 64, 3, padding=1)
        self.convd1 = nn.Conv2d(1, 64, 7, padding=3)
        self.convd2 = nn.Conv2d(64, 64, 3, padding=1)
        self.conv = nn.Conv2d(128, out_dim - 1, 3, padding=1)

    def forward(self, disp: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        cor = F.relu(self.convc2(F.relu(self.convc1(corr))))
        d = F.relu(self.convd2(F.relu(self.convd1(disp))))
        out = F.relu(self.conv(torch.cat([cor, d], dim=1)))
        return torch.cat([out, disp], dim=1)


class DispHead(nn.Module):
    """``conv2(relu(conv1(h)))``, 3x3 convs: ``B x in x H x W -> B x out x H x W``."""

    def __init__(self, *, input_dim: int = 128, hidden_dim: int = 256, output_dim: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(input_dim, hidden_dim, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden_dim, output_dim, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(x)))


class _MultiLevelBase(nn.Module):
    def _heads(self, hidden_dims, mask_channels: int):
        self.disp_head = DispHead(input_dim=hidden_dims[0], hidden_dim=256, output_dim=1)
        self.mask_feat_4 = nn.Sequential(nn.Conv2d(hidden_dims[0], mask_channels, 3, padding=1), nn.ReLU())

    def _mask(self, h4: torch.Tensor, need: bool) -> torch.Tensor | None:
        # Only the upsampler reads the mask features; in test mode that is the last iteration only.
        return self.mask_feat_4(h4) if need else None


class MultiLevelLSTMUpdate(_MultiLevelBase):
    """MoCha's update: ConvLSTMs at 1/16 (Mogrifier), 1/8, 1/4.

    Args:
        hidden_dims: ``(h4, h8, h16)`` widths (MoCha: 128 each).
        corr_channels: lookup channels (MoCha: 162).
        cell_aliasing: reproduce upstream's ``c = h_prev`` (default) or keep a real cell state.

    ``forward(state, gates, corr, disp)``:
        state: ``{"h": [h4, h8, h16], "c": [c4, c8, c16]}`` (``B x hidden x h_l x w_l``); updated copy returned.
        gates: per level ``(b_i, b_f, b_c, b_o)`` from the context network.
        corr: ``B x corr_channels x H/4 x W/4``; disp: ``B x 1 x H/4 x W/4``.
    Returns ``(state, mask_feat: B x 32 x H/4 x W/4, delta: B x 1 x H/4 x W/4)``; ``mask_feat`` is None when
    ``need_mask=False`` (iterations whose estimate is not upsampled).
    """

    n_gates = 4  # (b_i, b_f, b_c, b_o) per level

    def __init__(self, *, hidden_dims=(128, 128, 128), corr_channels: int = 162, cell_aliasing: bool = True,
                 mask_channels: int = 32):
        super().__init__()
        h4, h8, h16 = hidden_dims
        self.cell_aliasing = cell_aliasing
        self.encoder = BasicMotionEncoder(corr_channels, out_dim=128)
        self.lstm04 = ConvLSTMCell(hidden_dim=h4, input_dim=128 + h8)
        self.lstm08 = ConvLSTMCell(hidden_dim=h8, input_dim=h4 + h16)
        self.lstm16 = ConvLSTMCell(hidden_dim=h16, input_dim=h8, mogrifier=(h16 == h8))
        self._heads(hidden_dims, mask_channels)

    def init_state(self, hidden: list[torch.Tensor]) -> dict[str, list[torch.Tensor]]:
        """Initial state from the context network's ``tanh``-ed hidden maps (upstream: c = h)."""
        return {"h": list(hidden), "c": list(hidden)}

    def forward(self, state, gates, corr, disp, need_mask: bool = True):
        h = list(state["h"])
        # Aliasing: every level's cell input is that level's previous hidden state (pre-Mogrifier).
        c = list(h) if self.cell_aliasing else list(state["c"])
        c[2], h[2] = self.lstm16(c[2], h[2], *gates[2], pool2x(h[1]))
        c[1], h[1] = self.lstm08(c[1], h[1], *gates[1], pool2x(h[0]), interp(h[2], h[1]))
        motion = self.encoder(disp, corr)
        c[0], h[0] = self.lstm04(c[0], h[0], *gates[0], motion, interp(h[1], h[0]))
        new_state = {"h": h, "c": list(h) if self.cell_aliasing else c}
        return new_state, self._mask(h[0], need_mask), self.disp_head(h[0])


class MultiLevelGRUUpdate(_MultiLevelBase):
    """RAFT-Stereo / IGEV 3-level ConvGRU update (``gru04``, ``gru08``, ``gru16``).

    Same interface as :class:`MultiLevelLSTMUpdate` with gates ``(c_z, c_r, c_q)`` per level and
    state ``{"h": [h4, h8, h16]}``.
    """

    n_gates = 3  # (c_z, c_r, c_q) per level

    def __init__(self, *, hidden_dims=(128, 128, 128), corr_channels: int = 162, mask_channels: int = 32,
                 motion_dim: int = 128):
        super().__init__()
        h4, h8, h16 = hidden_dims
        self.encoder = BasicMotionEncoder(corr_channels, out_dim=motion_dim)
        self.gru04 = ConvGRU(hidden_dim=h4, input_dim=motion_dim + h8)
        self.gru08 = ConvGRU(hidden_dim=h8, input_dim=h4 + h16)
        self.gru16 = ConvGRU(hidden_dim=h16, input_dim=h8)
        self._heads(hidden_dims, mask_channels)

    def init_state(self, hidden: list[torch.Tensor]) -> dict[str, list[torch.Tensor]]:
        return {"h": list(hidden)}

    def forward(self, state, gates, corr, disp, need_mask: bool = True):
        h = list(state["h"])
        h[2] = self.gru16(h[2], *gates[2], pool2x(h[1]))
        h[1] = self.gru08(h[1], *gates[1], pool2x(h[0]), interp(h[2], h[1]))
        motion = self.encoder(disp, corr)
        h[0] = self.gru04(h[0], *gates[0], motion, interp(h[1], h[0]))
        return {"h": h}, self._mask(h[0], need_mask), self.disp_head(h[0])


UPDATE_KINDS = {"lstm": MultiLevelLSTMUpdate, "gru": MultiLevelGRUUpdate}


def _update_class(kind: str) -> type[MultiLevelLSTMUpdate] | type[MultiLevelGRUUpdate]:
    if kind not in UPDATE_KINDS:
        raise ValueError(f"unknown update operator {kind!r}; expected one of {list(UPDATE_KINDS)}")
    return UPDATE_KINDS[kind]


def update_gates(kind: str) -> int:
    """Context biases per level that update operator ``kind`` takes (LSTM 4, GRU 3).

    >>> update_gates("lstm"), update_gates("gru")
    (4, 3)
    """
    return _update_class(kind).n_gates


def build_update(*, kind: str, hidden_dims, corr_channels: int, cell_aliasing: bool = False,
                 mask_channels: int = 32) -> MultiLevelLSTMUpdate | MultiLevelGRUUpdate:
    """The update operator of a head: ``"lstm"`` (MoCha) or ``"gru"`` (IGEV).

    ``cell_aliasing``: the LSTM's upstream state aliasing (see :class:`MultiLevelLSTMUpdate`); the GRU
    has no cell state and ignores it.

    >>> type(build_update(kind="gru", hidden_dims=(8, 8, 8), corr_channels=18)).__name__
    'MultiLevelGRUUpdate'
    """
    cls = _update_class(kind)
    if cls is MultiLevelGRUUpdate:
        return cls(hidden_dims=hidden_dims, corr_channels=corr_channels, mask_channels=mask_channels)
    return cls(hidden_dims=hidden_dims, corr_channels=corr_channels, cell_aliasing=cell_aliasing,
               mask_channels=mask_channels)
