"""BEV semantic occupancy models on UnO's architecture (paper §3.3 and the appendix's baselines).

Every model answers ``model(points, points_batch, batch_size, queries) -> logits [B, Q, C]`` for BEV
queries [B, Q, 3] (x, y metres in the ego frame at t', t seconds after t'), one logit per class, and
offers ``encode`` / ``decode`` to answer many queries of one window from one encoding.

- ``BevUnO`` (``head: bev``): a pre-trained UnO whose query z is replaced by a learned scalar psi and
  whose occupancy output becomes one logit per class. **The z choice**: psi is a height in metres that
  goes through the decoder's normalisation like any z, initialised at ``psi_init`` (1.0 m above the
  ego frame's ground, mid-height of a car), so the fine-tuning starts from UnO's geometric occupancy at
  road-user height; ImplicitO instead drops z from its query features (below). Each class's logit
  starts as a copy of UnO's occupancy logit.
- ``ImplicitO`` (``head: implicito``): the same architecture with (x, y, t) query features, from scratch.

``trainable`` picks what fine-tuning updates: ``all`` (theta and psi, the paper's main setting),
``decoder`` (the paper's "UnO frozen": the LiDAR encoder is frozen, the 0.06 M-parameter decoder and psi
train) or ``head`` (psi and the output layer only). Frozen parts stay in eval mode (batch-norm
statistics and dropout untouched).
"""

import torch
from torch import nn

from uno.model.config import ModelConfig
from uno.model.decoder import ImplicitDecoder
from uno.model.uno import PARTS, UnO

TRAINABLE = ("all", "decoder", "head")


class _BevOnUnO(nn.Module):
    """UnO's encoder and decoder answering BEV queries; subclasses say how z enters."""

    def __init__(self, uno: UnO, classes: int, trainable: str = "all"):
        super().__init__()
        if trainable not in TRAINABLE:
            raise ValueError(f"argument 'trainable' must be one of {TRAINABLE}, got {trainable!r}")
        if not isinstance(classes, int) or classes < 1:
            raise ValueError(f"argument 'classes' must be a positive integer, got {classes!r}")
        self.uno, self.cfg, self.classes, self.trainable = uno, uno.cfg, classes, trainable

    def _freeze(self) -> None:
        for module in self._frozen():
            module.requires_grad_(False)

    def _frozen(self):
        if self.trainable == "all":
            return []
        encoder = [getattr(self.uno, part) for part in PARTS if part != "decoder"]
        if self.trainable == "decoder":
            return encoder
        d = self.uno.decoder
        return encoder + [m for name, m in d.named_children() if name != "logit"]

    def train(self, mode: bool = True):
        super().train(mode)
        for module in self._frozen():
            module.eval()
        return self

    def height(self, like: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def encode(self, points: torch.Tensor, points_batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        """History points [P, 4] -> Z [B, rows, cols, F] (see ``UnO.encode``)."""
        return self.uno.encode(points, points_batch, batch_size)

    def decode(self, z: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """Z and BEV queries [B, Q, 3] (x, y, t) -> logits [B, Q, C]."""
        if queries.dim() != 3 or queries.shape[-1] != 3:
            raise ValueError(f"{type(self).__name__}.decode: argument 'queries' must be [B, Q, 3] (x, y, t), "
                             f"got {tuple(queries.shape)}")
        q = torch.cat([queries[..., :2], self.height(queries), queries[..., 2:]], -1)
        out = self.uno.decode(z, q)
        return out[..., None] if self.classes == 1 else out

    def forward(self, points, points_batch, batch_size, queries):
        return self.decode(self.encode(points, points_batch, batch_size), queries)


class BevUnO(_BevOnUnO):
    """UnO fine-tuned for BEV semantic occupancy (module docstring); build with :meth:`from_uno`."""

    def __init__(self, cfg: ModelConfig, classes: int, trainable: str = "all", psi_init: float = 1.0):
        super().__init__(UnO(cfg), classes, trainable)
        self.uno.decoder.replace_output(classes)
        self.psi = nn.Parameter(torch.tensor(float(psi_init)))
        self._freeze()

    @classmethod
    def from_uno(cls, uno: UnO, classes: int, trainable: str = "all", psi_init: float = 1.0) -> "BevUnO":
        """The BEV model of a pre-trained UnO (its weights are copied; each class logit starts as UnO's)."""
        model = cls(uno.cfg, 1, trainable, psi_init)
        model.uno.load_state_dict(uno.state_dict())
        model.uno.decoder.replace_output(classes)
        model.classes = classes
        model._freeze()
        return model.to(next(uno.parameters()).device)

    def height(self, like: torch.Tensor) -> torch.Tensor:
        """The learned height psi (metres) as the query z [..., 1] for queries ``like`` [..., 3]."""
        return self.psi.to(like.dtype).expand(like.shape[:-1] + (1,))


class ImplicitO(_BevOnUnO):
    """The ImplicitO baseline: UnO's architecture with (x, y, t) query features, trained from scratch."""

    def __init__(self, cfg: ModelConfig, classes: int, trainable: str = "all"):
        uno = UnO(cfg)
        uno.decoder = ImplicitDecoder(cfg, outputs=classes, use_z=False)
        super().__init__(uno, classes, trainable)
        self._freeze()

    def height(self, like: torch.Tensor) -> torch.Tensor:
        """Zeros [..., 1] for queries ``like`` [..., 3]: a z the BEV decoder ignores."""
        return like.new_zeros(like.shape[:-1] + (1,))  # a placeholder the decoder drops
