"""The implicit occupancy decoder of the paper's appendix (after ImplicitO, Agro et al. 2023): offset
prediction, feature aggregation at q and q + dq, and three ConvONet-style residual blocks -> one logit."""

import torch
from torch import nn

from uno.model import ops
from uno.model.config import ModelConfig


class ResidualFC(nn.Module):
    """ConvONet's fully connected residual layer: x + fc2(relu(fc1(relu(x)))). x [..., width] -> same."""

    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(width, hidden)
        self.fc2 = nn.Linear(hidden, width)
        # Each layer starts as the identity (ConvONet zeroes this weight; the bias too here).
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [..., width] -> x + fc2(relu(fc1(relu(x)))) [..., width]."""
        return x + self.fc2(torch.relu(self.fc1(torch.relu(x))))


class ImplicitDecoder(nn.Module):
    """Z [B, rows, cols, F] (channels-last) and queries [B, Q, 4] (x, y, z metres, t seconds) -> occupancy
    logits [B, Q] (``outputs`` = 1) or [B, Q, outputs].

    ``use_z=False`` is ImplicitO's BEV decoder: the query features are (x, y, t) and z is ignored.
    """

    def __init__(self, cfg: ModelConfig, outputs: int = 1, use_z: bool = True):
        super().__init__()
        self.cfg = cfg
        self.outputs, self.use_z = outputs, use_z
        f, hidden, width = cfg.features, cfg.decoder_hidden, cfg.decoder_width
        dims = 4 if use_z else 3
        # Offset prediction: dq in cells of Z.
        self.offset_feature = nn.Linear(f, hidden)
        self.offset_query = nn.Linear(dims, hidden)
        self.offset_residual = ResidualFC(hidden, hidden)
        self.offset = nn.Linear(hidden, 2)
        # The paper's initialisation: small enough that q + dq stays near q, large enough not to get stuck.
        nn.init.normal_(self.offset.weight, std=cfg.offset_init_std)
        nn.init.zeros_(self.offset.bias)
        # Occupancy prediction from the 2F aggregated features.
        self.query_in = nn.Linear(dims, width)
        self.feature_in = nn.ModuleList(nn.Linear(2 * f, width) for _ in range(cfg.decoder_blocks))
        self.blocks = nn.ModuleList(ResidualFC(width, hidden) for _ in range(cfg.decoder_blocks))
        self.logit = nn.Linear(width, outputs)

    def locate(self, queries: torch.Tensor) -> torch.Tensor:
        """Queries [B, Q, 4] in metres -> their (x, y) in pixel units of Z [B, Q, 2] (column, row)."""
        # Python scalars, not a tensor made on the host: no host-to-device copy (CUDA-graph capturable).
        column = queries[..., 0] - self.cfg.x_range[0]
        row = queries[..., 1] - self.cfg.y_range[0]
        return torch.stack((column, row), dim=-1) / self.cfg.z_cell

    def forward(self, z: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """Z [B, rows, cols, F] and queries [B, Q, 4] (metres, seconds) -> logits [B, Q] or [B, Q, outputs]."""
        loc = self.locate(queries)
        q = self.cfg.normalise(queries)
        if not self.use_z:
            q = q[..., [0, 1, 3]]
        z_q = ops.gather(z, loc[:, :, None])                                # [B, Q, F]
        h = self.offset_residual(self.offset_feature(z_q) + self.offset_query(q))
        dq = self.offset(torch.relu(h))  # bf16 under autocast; loc + dq stays in the queries' dtype
        z_r = ops.gather(z, (loc + dq)[:, :, None])
        net = self.query_in(q)
        for block, feature in zip(self.blocks, self.block_features(z_q, z_r).chunk(len(self.blocks), dim=-1)):
            net = block(net + feature)
        out = self.logit(torch.relu(net))
        return out.squeeze(-1) if self.outputs == 1 else out

    def block_features(self, z_q: torch.Tensor, z_r: torch.Tensor) -> torch.Tensor:
        """Every block's feature input, ``feature_in[i](cat(z_q, z_r))`` side by side [B, Q, blocks * width],
        as two matrix products over all blocks at once: the [B, Q, 2F] concatenation is never formed and the
        gathered features are read once, not once per block."""
        f = z_q.shape[-1]
        weight = torch.cat([layer.weight for layer in self.feature_in])    # [blocks * width, 2F]
        bias = torch.cat([layer.bias for layer in self.feature_in])
        first = nn.functional.linear(z_q, weight[:, :f], bias)
        return torch.addmm(first.flatten(0, -2), z_r.flatten(0, -2), weight[:, f:].T).view(first.shape)

    def replace_output(self, outputs: int) -> None:
        """Replaces the output layer by one of ``outputs`` logits, each starting as a copy of the current
        first logit: the BEV stage's per-class head starts from the pre-trained occupancy output."""
        old = self.logit
        self.logit = nn.Linear(old.in_features, outputs).to(old.weight.device, old.weight.dtype)
        with torch.no_grad():
            self.logit.weight.copy_(old.weight[:1].expand(outputs, -1))
            self.logit.bias.copy_(old.bias[:1].expand(outputs))
        self.outputs = outputs
