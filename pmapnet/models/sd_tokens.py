"""The SD map as polyline tokens (``model.sd_input = "tokens"`` or ``"both"``): :class:`TokenEncoder`.

A token is one clipped piece of an OSM way, resampled to K points in the ego frame (x forward, y left,
metres; ``sdprior.vectors.sd.sd_tokens``), with A integer attributes (the preset's category, ``highway``,
``oneway``, ``lanes``, ``layer``, ``bridge``, ``tunnel``: sdprior's vocabularies). As SMERF encodes its
11-point polylines, each point gets a sine position encoding of its coordinates; unlike SMERF's
flattened 11 × 32 vector, the points here pass a shared MLP with the point's place along the piece and
its heading, and are max-pooled per token (PointNet's pooling: any K, and a piece is read the same
wherever it was cut). Each attribute has a learned embedding (``attributes = False``: none, geometry
only), added to the pooled feature; then ``layers`` post-norm transformer layers over the tokens with a
key padding mask.

Positions: the encoder also returns each token's key position encoding, DETR's normalised sine encoding
(the one the BEV queries get on their grid, :class:`~.fusion.blocks.SineEmbedding`) evaluated at the
token's own centre, so that a query and a key at the same ground point carry the same encoding; the
raster path's per-cell grid encoding is not used for tokens.

Batch keys: ``sd_points`` (B, P, K, 2) float32 metres, ``sd_attributes`` (B, P, A) int64, ``sd_mask``
(B, P) bool (True: a real token; padding and dropped tokens False).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

#: the batch keys of the tokens
TOKEN_KEYS = ("sd_points", "sd_attributes", "sd_mask")


def sine_features(coords: Tensor, n_feats: int, temperature: float = 10000.0) -> Tensor:
    """DETR's sine encoding of coordinates already scaled to radians: (..., C) → (..., C · n_feats), each
    coordinate's ``n_feats`` features (sin, cos interleaved by pairs) in the order of the coordinates."""
    i = torch.arange(n_feats, dtype=torch.float32, device=coords.device)
    dim_t = temperature ** (2 * torch.div(i, 2, rounding_mode="floor") / n_feats)
    pos = coords.to(torch.float32)[..., None] / dim_t  # (..., C, n)
    pos = torch.stack([pos[..., 0::2].sin(), pos[..., 1::2].cos()], dim=-1).flatten(-2)
    return pos.flatten(-2)


def grid_fractions(points: Tensor, range_m: tuple[float, float]) -> Tensor:
    """Ego-frame points (..., 2: x forward, y left, metres) → (..., 2: row, column) as fractions of the
    patch (0 at the back/right edge, 1 at the front/left edge): the grid's row = (y + Y/2)/Y, column =
    (x + X/2)/X."""
    rx, ry = float(range_m[0]), float(range_m[1])
    return torch.stack([(points[..., 1] + ry / 2) / ry, (points[..., 0] + rx / 2) / rx], dim=-1)


def key_positions(points: Tensor, mask: Tensor, range_m: tuple[float, float], d_model: int) -> Tensor:
    """(B, P, d_model) position encodings of the tokens at their centres (mean of their points), in the
    frame of :class:`~.fusion.blocks.SineEmbedding` on the BEV grid: y features first, scale 2π."""
    centre = points.mean(dim=2)  # (B, P, 2)
    frac = grid_fractions(centre, range_m) * (2 * math.pi)
    pos = sine_features(frac, d_model // 2)
    return pos * mask[..., None].to(pos.dtype)


class TokenEncoder(nn.Module):
    """SD polyline tokens → (B, P, d_model) features and (B, P, d_model) key positions (module docstring).

    ``vocab_sizes``: the size of each attribute's vocabulary (A entries, sdprior's order); ``point_feats``: sine
    features per coordinate (SMERF: 16); ``layers``/``heads``/``ffn``/``dropout``: the transformer over
    the tokens (0 layers: none); ``attributes``: use the attribute embeddings (False: geometry only).
    """

    def __init__(
        self,
        d_model: int,
        vocab_sizes: Sequence[int],
        layers: int = 0,
        heads: int = 4,
        ffn: int = 128,
        dropout: float = 0.0,
        attributes: bool = True,
        point_feats: int = 16,
    ) -> None:
        super().__init__()
        self.d_model = d_model
        self.point_feats = point_feats
        self.vocab_sizes = tuple(int(v) for v in vocab_sizes)
        self.use_attributes = bool(attributes)
        # per point: sine PE of (x, y) + its place along the piece (0..1) + unit heading (2)
        self.point_mlp = nn.Sequential(
            nn.Linear(2 * point_feats + 3, d_model), nn.ReLU(inplace=True), nn.Linear(d_model, d_model)
        )
        self.embeddings = nn.ModuleList(nn.Embedding(v, d_model) for v in self.vocab_sizes) if attributes else None
        self.out_norm = nn.LayerNorm(d_model)
        self.layers = (
            nn.TransformerEncoder(
                nn.TransformerEncoderLayer(d_model, heads, ffn, dropout, batch_first=True),
                layers,
                enable_nested_tensor=False,
            )
            if layers > 0
            else None
        )

    def forward(
        self, points: Tensor, attributes: Tensor, mask: Tensor, range_m: tuple[float, float]
    ) -> tuple[Tensor, Tensor]:
        """``points`` (B, P, K, 2) ego metres, ``attributes`` (B, P, A) int64, ``mask`` (B, P) bool, on a
        patch of ``range_m`` (X forward, Y lateral metres: the points are normalised by it) → features
        (B, P, d) (zero at masked tokens) and key positions (B, P, d)."""
        b, p, k, _ = points.shape
        mask = mask.to(torch.bool)
        points = points.to(torch.float32)
        frac = grid_fractions(points, range_m) * (2 * math.pi)
        pe = sine_features(frac, self.point_feats)  # (B, P, K, 2F)
        place = torch.linspace(0.0, 1.0, k, device=points.device).expand(b, p, k)[..., None]
        step = torch.diff(points, dim=2)
        step = torch.cat([step, step[:, :, -1:]], dim=2) if k > 1 else torch.zeros_like(points)
        heading = step / step.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        x = self.point_mlp(torch.cat([pe, place, heading], dim=-1)).amax(dim=2)  # (B, P, d)
        if self.embeddings is not None:
            if attributes.shape[-1] != len(self.embeddings):
                raise ValueError(
                    f"the tokens carry {attributes.shape[-1]} attributes; the encoder was built for "
                    f"{len(self.embeddings)} (sdprior's SD vocabularies)"
                )
            for a, embedding in enumerate(self.embeddings):
                x = x + embedding(attributes[..., a])
        x = self.out_norm(x)
        if self.layers is not None and p > 0:
            # a sample without tokens would leave every key masked (NaN attention): let it see its
            # (zeroed) tokens, whose outputs are zeroed again below
            pad = ~mask
            empty = pad.all(dim=1, keepdim=True)
            x = self.layers(x, src_key_padding_mask=pad & ~empty)
        x = x * mask[..., None].to(x.dtype)
        return x, key_positions(points, mask, range_m, self.d_model)


def token_vocab_sizes(configured: Sequence[int] = ()) -> tuple[int, ...]:
    """The attribute vocabulary sizes of the tokens, in sdprior's attribute order: ``configured``
    (``model.token_vocab``) when given, else sdprior's (``SD_VOCABULARY_SIZES`` of ``SD_ATTRIBUTES``)."""
    from ..errors import ConfigError

    if configured:
        return tuple(int(v) for v in configured)
    try:
        from sdprior.vectors import sd as sd_vectors
    except ImportError:
        raise ConfigError(
            "this sdprior has no SD vectors (sdprior.vectors.sd); polyline tokens need it (or set model.token_vocab)",
            key="model.sd_input",
        ) from None
    return tuple(int(sd_vectors.SD_VOCABULARY_SIZES[name]) for name in sd_vectors.SD_ATTRIBUTES)
