"""The vanilla NeRF MLP (Mildenhall et al. 2020), laid out like nerf-pytorch.

Parameter names match nerf-pytorch (``pts_linears.{i}``, ``alpha_linear``, ``feature_linear``,
``views_linears.0``, ``rgb_linear``) so that importing a checkpoint is a rename-free copy, and
the point layers are an indexable ``ModuleList`` so that the first k of them can be cut out as
the frozen geometry trunk the occupancy head sits on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class NerfConfig:
    """Architecture of one NeRF MLP. Defaults are the paper's (W=128) nerf-pytorch layout."""

    depth: int = 8
    width: int = 128
    pos_freqs: int = 10  # L for x; the identity is included too
    dir_freqs: int = 4  # L for the view direction
    skips: tuple[int, ...] = (4,)  # the encoded input is concatenated after these layer indices

    def to_dict(self) -> dict:
        d = asdict(self)
        d["skips"] = list(self.skips)
        return d

    @staticmethod
    def from_dict(d: dict) -> "NerfConfig":
        known = {k: d[k] for k in ("depth", "width", "pos_freqs", "dir_freqs", "skips") if k in d}
        if "skips" in known:
            known["skips"] = tuple(int(s) for s in known["skips"])
        return NerfConfig(**known)


class PositionalEncoding(nn.Module):
    """gamma(p) = [p, sin(2^0 p), cos(2^0 p), ..., sin(2^(L-1) p), cos(2^(L-1) p)].

    The same ordering and frequencies (no pi factor) as nerf-pytorch's embedder, which imported
    checkpoints depend on.
    """

    def __init__(self, num_freqs: int, in_dims: int = 3) -> None:
        super().__init__()
        self.num_freqs = num_freqs
        self.in_dims = in_dims
        self.register_buffer("freqs", 2.0 ** torch.arange(num_freqs, dtype=torch.float32), persistent=False)

    @property
    def out_dims(self) -> int:
        return self.in_dims * (1 + 2 * self.num_freqs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = x[..., None, :] * self.freqs[:, None]  # (..., L, 3)
        enc = torch.stack((torch.sin(xf), torch.cos(xf)), dim=-2)  # (..., L, 2, 3)
        return torch.cat((x, enc.flatten(-3)), dim=-1)


class NeRF(nn.Module):
    """Density sigma(x) and view-dependent colour c(x, d).

    ``sigma`` is returned raw (pre-ReLU) as nerf-pytorch's ``alpha_linear`` gives it; rendering
    applies the ReLU.
    """

    def __init__(self, config: NerfConfig = NerfConfig()) -> None:
        super().__init__()
        self.config = config
        W = config.width
        self.embed_pos = PositionalEncoding(config.pos_freqs)
        self.embed_dir = PositionalEncoding(config.dir_freqs)
        cin = self.embed_pos.out_dims
        layers = [nn.Linear(cin, W)]
        for i in range(config.depth - 1):
            layers.append(nn.Linear(W + cin if i in config.skips else W, W))
        self.pts_linears = nn.ModuleList(layers)
        self.alpha_linear = nn.Linear(W, 1)
        self.feature_linear = nn.Linear(W, W)
        self.views_linears = nn.ModuleList([nn.Linear(self.embed_dir.out_dims + W, W // 2)])
        self.rgb_linear = nn.Linear(W // 2, 3)
        # A positive density bias at initialisation: with ReLU on sigma, a start where the raw
        # density is negative everywhere has zero gradient and never learns (seen at W=32).
        nn.init.constant_(self.alpha_linear.bias, 0.5)

    def trunk_features(self, x: torch.Tensor, k: int) -> torch.Tensor:
        """ReLU output of point layer k (1-based): what an occupancy head attached at depth k sees."""
        if not 1 <= k <= self.config.depth:
            raise ValueError(f"attachment depth k={k} outside 1..{self.config.depth}")
        enc = self.embed_pos(x)
        h = enc
        for i in range(k):
            if i > 0 and (i - 1) in self.config.skips:
                h = torch.cat((enc, h), dim=-1)
            h = torch.relu(self.pts_linears[i](h))
        return h

    def _point_features(self, x: torch.Tensor) -> torch.Tensor:
        enc = self.embed_pos(x)
        h = enc
        for i, layer in enumerate(self.pts_linears):
            h = torch.relu(layer(h))
            if i in self.config.skips:
                h = torch.cat((enc, h), dim=-1)
        return h

    def density(self, x: torch.Tensor) -> torch.Tensor:
        """Raw (pre-ReLU) density at world points x, shape (..., )."""
        return self.alpha_linear(self._point_features(x)).squeeze(-1)

    def forward(self, x: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(raw sigma (...,), rgb in [0,1] (..., 3)) at points x with unit view directions d."""
        h = self._point_features(x)
        sigma = self.alpha_linear(h).squeeze(-1)
        feat = self.feature_linear(h)
        h = torch.relu(self.views_linears[0](torch.cat((feat, self.embed_dir(d)), dim=-1)))
        rgb = torch.sigmoid(self.rgb_linear(h))
        return sigma, rgb


def trunk_state_dict(model: NeRF, k: int) -> dict[str, torch.Tensor]:
    """The weights of point layers 1..k, keyed like the full model so either side can load them."""
    sd = model.state_dict()
    keep = {f"pts_linears.{i}.{p}" for i in range(k) for p in ("weight", "bias")}
    return {name: t.detach().clone().contiguous() for name, t in sd.items() if name in keep}
