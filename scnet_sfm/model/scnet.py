"""SC-Net: robust correspondence learning via spatial and cross-channel context.

One readable file: helpers and blocks first, then :class:`SCNet`. Equation numbers refer to the
AAAI 2026 paper; every choice the paper leaves open is listed in ``docs/architecture.md``.

Shapes: ``B`` pairs, ``N`` correspondences, ``C`` channels, ``K`` grid size (``K*K`` cells),
``H`` attention heads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from ..config import from_mapping
from ..errors import ConfigError

# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SCNetConfig:
    """Every hyper-parameter of SC-Net, with the paper's defaults.

    Attributes:
        num_layers: rectifying layers L (paper: 6).
        grid_size: K, the motion field is a K x K grid over [-1, 1]^2 (paper: 16).
        channels: C, width of motion features and of the finest field level (paper: 128).
        num_heads: heads of every attention block (paper: 4).
        num_patches: P, tokens per scale in the motion feature modulator (paper: 16); a
            square number whose side divides every encoder level's size.
        encoder_depths: spatial transformer blocks per encoder level (Swin-Unet uses 2); the
            number of entries is the number of encoder levels, each halving the field and
            doubling the width. The decoder mirrors it.
        bottleneck_depth: transformer blocks at the coarsest level.
        window_size: side of the (shifted) attention windows of the spatial blocks.
        mlp_ratio: hidden width factor of the transformer feed-forward networks.
        msffn_kernels: depth-wise kernel sizes of the two MSFFN paths (eq. 12-13).
        msffn_expansion: hidden width factor of the MSFFN.
        msffn_recursions: recursive LN skips r = 0..R-1 in eq. 13 (paper: 3).
        resblocks: ResBlocks before the logit / weight head of each layer (paper: 2).
        detach_soft_filter: the previous layer's logits enter soft filtering (eq. 7) without
            a gradient, as in OANet's and MSGSA's code; training only (docs/training.md says
            which the shipped weights used).
    """

    num_layers: int = 6
    grid_size: int = 16
    channels: int = 128
    num_heads: int = 4
    num_patches: int = 16
    encoder_depths: tuple[int, ...] = (2, 2)
    bottleneck_depth: int = 2
    window_size: int = 4
    mlp_ratio: float = 2.0
    msffn_kernels: tuple[int, int] = (3, 5)
    msffn_expansion: float = 2.0
    msffn_recursions: int = 3
    resblocks: int = 2
    detach_soft_filter: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "encoder_depths", tuple(self.encoder_depths))
        object.__setattr__(self, "msffn_kernels", tuple(self.msffn_kernels))
        if self.channels % self.num_heads:
            raise ConfigError(f"channels ({self.channels}) must divide by num_heads")
        if not self.encoder_depths:
            raise ConfigError("encoder_depths needs at least one level")
        if len(self.msffn_kernels) != 2:
            raise ConfigError("msffn_kernels needs exactly two kernel sizes (two paths)")
        side = math.isqrt(self.num_patches)
        if side * side != self.num_patches:
            raise ConfigError(f"num_patches ({self.num_patches}) must be a square number")
        for level in range(len(self.encoder_depths) + 1):
            size = self.grid_size / 2**level
            if size != int(size) or size < 1:
                raise ConfigError(
                    f"grid_size {self.grid_size} cannot be halved {level} times "
                    f"for {len(self.encoder_depths)} encoder levels"
                )
        for level in range(len(self.encoder_depths)):
            if (self.grid_size // 2**level) % side:
                raise ConfigError(
                    f"patch grid side {side} must divide encoder level size "
                    f"{self.grid_size // 2**level}"
                )

    @classmethod
    def from_dict(cls, values: dict) -> SCNetConfig:
        """Build a config from a mapping, rejecting unknown keys."""
        return from_mapping(cls, values)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def preset(cls, name: str) -> SCNetConfig:
        """``paper``: the published setting; ``small``: a CPU-friendly model; ``tiny``: the
        smallest sensible network, for tests and quick experiments."""
        if name not in PRESETS:
            raise ConfigError(f"unknown model preset {name!r}; choose from {sorted(PRESETS)}")
        return PRESETS[name]


PRESETS = {
    "paper": SCNetConfig(),
    "small": SCNetConfig(
        num_layers=4,
        grid_size=8,
        channels=64,
        num_heads=4,
        num_patches=4,
        encoder_depths=(1, 1),
        bottleneck_depth=1,
        window_size=4,
    ),
    "tiny": SCNetConfig(
        num_layers=2,
        grid_size=8,
        channels=32,
        num_heads=4,
        num_patches=4,
        encoder_depths=(1, 1),
        bottleneck_depth=1,
    ),
}

# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def mlp(dims: list[int]) -> nn.Sequential:
    """Point-wise MLP with GELU between layers (no activation after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


def grid_coordinates(size: int, device: torch.device | None = None) -> torch.Tensor:
    """Cell centres of a size x size grid over [-1, 1]^2, row-major (v, then u). [K*K, 2]."""
    centres = (torch.arange(size, device=device, dtype=torch.float32) + 0.5) / size * 2 - 1
    v, u = torch.meshgrid(centres, centres, indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1)


def masked_fill_keys(scores: torch.Tensor, key_mask: torch.Tensor | None) -> torch.Tensor:
    """Exclude padded keys from a softmax: scores [B, H, Q, N] (or an additive attention mask of
    that shape), key_mask [B, N] (True = real)."""
    if key_mask is None:
        return scores
    # A finite minimum keeps rows without any real key finite (uniform, then zeroed values).
    return scores.masked_fill(~key_mask[:, None, None, :], torch.finfo(scores.dtype).min)


def masked_instance_norm(x: torch.Tensor, mask: torch.Tensor | None, eps: float = 1e-5):
    """Context normalization over correspondences (OANet), ignoring padding. x [B, N, C]."""
    # Spelled out rather than Tensor.var, which is several times slower over dim 1 on a CPU
    # (docs/performance.md).
    if mask is None:
        centred = x - x.mean(dim=1, keepdim=True)
        var = (centred * centred).mean(dim=1, keepdim=True)
    else:
        weight = mask[..., None].to(x.dtype)
        count = weight.sum(dim=1, keepdim=True).clamp(min=1)
        centred = x - (x * weight).sum(dim=1, keepdim=True) / count
        var = (centred * centred * weight).sum(dim=1, keepdim=True) / count
    return centred * torch.rsqrt(var + eps)


def weighted_eight_point(corr: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Essential matrices from weighted correspondences (Yi et al. 2018, batched).

    Args:
        corr: [B, N, 4] normalized (x1, y1, x2, y2).
        weights: [B, N] non-negative, zero for padding.
    Returns:
        E: [B, 3, 3] fp32 with x2^T E x1 = 0, unit Frobenius norm. The solve runs in fp64: the
        Gram matrix is not normalized, so its entries span many orders of magnitude, and the
        9 x 9 eigen-problem loses precision in fp32 (and the eigenvector in half precision);
        at 9 x 9 fp64 costs nothing.
    """
    with torch.autocast(device_type=corr.device.type, enabled=False):
        corr = corr.double()
        weights = weights.double()
        x1, y1, x2, y2 = corr.unbind(dim=-1)
        ones = torch.ones_like(x1)
        rows = torch.stack([x2 * x1, x2 * y1, x2, y2 * x1, y2 * y1, y2, x1, y1, ones], dim=-1)
        # Normalizing the weights keeps X^T W X at a scale independent of N.
        weights = weights / weights.sum(dim=-1, keepdim=True).clamp(min=1e-12)
        gram = rows.transpose(1, 2) @ (rows * weights[..., None])
        _, eigenvectors = torch.linalg.eigh(gram)
        essential = eigenvectors[..., 0].reshape(-1, 3, 3)
        essential = essential / essential.flatten(1).norm(dim=-1)[:, None, None].clamp(min=1e-12)
    return essential.float()


# --------------------------------------------------------------------------------------------
# Adaptive Focused Regularization (AFR) and Position-Aware Recovery (PAR)
# --------------------------------------------------------------------------------------------


class PositionAwareAttention(nn.Module):
    """Multi-head attention with a shared positional correlation (eq. 5).

    ``softmax(Q K^T / sqrt(C_qk) + leaky_relu(alpha_h * S / sqrt(C) + beta_h)) diag(w) V``,
    then an output projection and the message-passing update ``q + MLP([q || message])``.
    """

    def __init__(self, channels: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = channels // num_heads
        self.query = nn.Linear(channels, channels)
        self.key = nn.Linear(channels, channels)
        self.value = nn.Linear(channels, channels)
        self.merge = nn.Linear(channels, channels)
        self.alpha = nn.Parameter(torch.ones(num_heads))
        self.beta = nn.Parameter(torch.zeros(num_heads))
        self.update = mlp([2 * channels, 2 * channels, channels])
        self.norm = nn.LayerNorm(channels)

    def split_heads(self, x: torch.Tensor) -> torch.Tensor:
        batch, length, _ = x.shape
        return x.view(batch, length, self.num_heads, self.head_dim).transpose(1, 2)

    def forward(
        self,
        queries: torch.Tensor,
        keys: torch.Tensor,
        correlation: torch.Tensor,
        value_weights: torch.Tensor | None = None,
        key_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """queries [B, Q, C], keys [B, N, C], correlation S [B, Q, N], value_weights [B, N]."""
        q = self.split_heads(self.query(queries))
        k = self.split_heads(self.key(keys))
        v = self.split_heads(self.value(keys))
        # The [B, H, Q, N] tensors dominate: the scale goes on the per-head scalars, and the
        # position term is the additive mask of one fused attention kernel, which never stores
        # the scores or their softmax whole.
        scale = self.alpha / math.sqrt(self.num_heads * self.head_dim)
        position = (
            correlation[:, None] * scale[None, :, None, None] + self.beta[None, :, None, None]
        )
        position = F.leaky_relu(position, negative_slope=0.2, inplace=True)
        position = masked_fill_keys(position, key_mask)
        if value_weights is not None:  # soft filtering, eq. 7: diag(sigmoid(z)) V
            v = v * value_weights[:, None, :, None]
        if key_mask is not None:
            v = v * key_mask[:, None, :, None]
        message = F.scaled_dot_product_attention(q, k, v, attn_mask=position)
        message = message.transpose(1, 2).reshape(queries.shape)
        message = self.merge(message)
        return queries + self.update(torch.cat([self.norm(queries), message], dim=-1))


class ResBlock(nn.Module):
    """PointCN ResBlock (OANet): two (linear, context norm, ReLU) steps and a skip."""

    def __init__(self, channels: int):
        super().__init__()
        self.linear1 = nn.Linear(channels, channels)
        self.linear2 = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        y = F.relu(masked_instance_norm(self.linear1(x), mask))
        y = masked_instance_norm(self.linear2(y), mask)
        return F.relu(x + y)


# --------------------------------------------------------------------------------------------
# Bilateral Field Adjustment (BFA): hierarchical encoder-decoder
# --------------------------------------------------------------------------------------------


def window_partition(x: torch.Tensor, window: int) -> torch.Tensor:
    """[B, S, S, C] -> [B * windows, window * window, C]."""
    batch, size, _, channels = x.shape
    x = x.view(batch, size // window, window, size // window, window, channels)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(-1, window * window, channels)


def window_merge(windows: torch.Tensor, window: int, size: int) -> torch.Tensor:
    """Inverse of :func:`window_partition`: -> [B, S, S, C]."""
    channels = windows.shape[-1]
    x = windows.view(-1, size // window, size // window, window, window, channels)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(-1, size, size, channels)


class SpatialTransformerBlock(nn.Module):
    """Swin Transformer block: (shifted) window attention with relative position bias + MLP."""

    def __init__(
        self, channels: int, num_heads: int, size: int, window: int, shift: bool, mlp_ratio: float
    ):
        super().__init__()
        self.size = size
        self.window = min(window, size)
        # A window that covers the whole field has nothing to shift across.
        self.shift = self.window // 2 if shift and self.window < size else 0
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(channels)
        self.qkv = nn.Linear(channels, 3 * channels)
        self.proj = nn.Linear(channels, channels)
        self.norm2 = nn.LayerNorm(channels)
        self.ffn = mlp([channels, int(channels * mlp_ratio), channels])
        self.relative_bias = nn.Parameter(torch.zeros((2 * self.window - 1) ** 2, num_heads))
        nn.init.trunc_normal_(self.relative_bias, std=0.02)
        self.register_buffer("bias_index", self._relative_index(self.window), persistent=False)
        self.register_buffer("shift_mask", self._shift_mask(), persistent=False)

    @staticmethod
    def _relative_index(window: int) -> torch.Tensor:
        coords = torch.stack(
            torch.meshgrid(torch.arange(window), torch.arange(window), indexing="ij")
        ).flatten(1)
        relative = (coords[:, :, None] - coords[:, None, :]).permute(1, 2, 0) + window - 1
        return relative[..., 0] * (2 * window - 1) + relative[..., 1]

    def _shift_mask(self) -> torch.Tensor | None:
        """Forbid attention between cells that the cyclic shift brought together."""
        if not self.shift:
            return None
        region = torch.zeros(1, self.size, self.size, 1)
        bounds = (
            slice(0, -self.window),
            slice(-self.window, -self.shift),
            slice(-self.shift, None),
        )
        for label, (rows, cols) in enumerate((r, c) for r in bounds for c in bounds):
            region[:, rows, cols, :] = label
        labels = window_partition(region, self.window).squeeze(-1)
        return (labels[:, None, :] != labels[:, :, None]).float() * -100.0

    def attend(self, x: torch.Tensor) -> torch.Tensor:
        batch_windows, length, channels = x.shape
        qkv = self.qkv(x).view(batch_windows, length, 3, self.num_heads, -1).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        scores = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
        bias = self.relative_bias[self.bias_index.reshape(-1)].view(length, length, -1)
        scores = scores + bias.permute(2, 0, 1)[None]
        if self.shift_mask is not None:
            windows = self.shift_mask.shape[0]
            scores = scores.view(-1, windows, self.num_heads, length, length)
            scores = (scores + self.shift_mask[None, :, None]).view(
                -1, self.num_heads, length, length
            )
        out = torch.softmax(scores, dim=-1) @ v
        return self.proj(out.transpose(1, 2).reshape(batch_windows, length, channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, S, S, C] -> [B, S, S, C]."""
        shortcut = x
        x = self.norm1(x)
        if self.shift:
            x = torch.roll(x, shifts=(-self.shift, -self.shift), dims=(1, 2))
        x = window_merge(self.attend(window_partition(x, self.window)), self.window, self.size)
        if self.shift:
            x = torch.roll(x, shifts=(self.shift, self.shift), dims=(1, 2))
        x = shortcut + x
        return x + self.ffn(self.norm2(x))


class SpatialStage(nn.Sequential):
    """Alternating regular / shifted window blocks at one resolution."""

    def __init__(self, depth: int, channels: int, config: SCNetConfig, size: int):
        super().__init__(
            *(
                SpatialTransformerBlock(
                    channels,
                    config.num_heads,
                    size,
                    config.window_size,
                    i % 2 == 1,
                    config.mlp_ratio,
                )
                for i in range(depth)
            )
        )


class PatchMerging(nn.Module):
    """Swin down-sampling: 2 x 2 neighbours concatenated, LN, linear 4C -> 2C. Halves S."""

    def __init__(self, channels: int):
        super().__init__()
        self.norm = nn.LayerNorm(4 * channels)
        self.reduce = nn.Linear(4 * channels, 2 * channels, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        parts = [x[:, i::2, j::2] for j in (0, 1) for i in (0, 1)]
        return self.reduce(self.norm(torch.cat(parts, dim=-1)))


class PatchExpanding(nn.Module):
    """Swin-Unet up-sampling: linear C -> 2C, pixel shuffle to 2S x 2S with C / 2, LN."""

    def __init__(self, channels: int):
        super().__init__()
        self.expand = nn.Linear(channels, 2 * channels, bias=False)
        self.norm = nn.LayerNorm(channels // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, size, _, channels = x.shape
        x = self.expand(x).view(batch, size, size, 2, 2, channels // 2)
        x = x.permute(0, 1, 3, 2, 4, 5).reshape(batch, 2 * size, 2 * size, channels // 2)
        return self.norm(x)


class PositionSensitiveFusion(nn.Module):
    """PCFF (eq. 8-10): coordinate-attention gate between skip T and up-sampled D.

    ``U = [D || T]``; ``R = sigmoid(F_h(pool_h U) + F_w(pool_w U))``; ``R * T + (1 - R) * D``.
    ``F_h`` and ``F_w`` share their first (non-linear) transformation, as in coordinate attention.
    """

    def __init__(self, channels: int, reduction: int = 4):
        super().__init__()
        hidden = max(8, 2 * channels // reduction)
        self.shared = nn.Sequential(nn.Linear(2 * channels, hidden), nn.GELU())
        self.along_h = nn.Linear(hidden, channels)
        self.along_w = nn.Linear(hidden, channels)

    def forward(self, upsampled: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        """upsampled D, skip T: [B, S, S, C] -> [B, S, S, C]."""
        stacked = torch.cat([upsampled, skip], dim=-1)
        pooled_h = self.shared(stacked.mean(dim=2))  # [B, S(rows), hidden]
        pooled_w = self.shared(stacked.mean(dim=1))  # [B, S(cols), hidden]
        gate = torch.sigmoid(self.along_h(pooled_h)[:, :, None] + self.along_w(pooled_w)[:, None])
        return gate * skip + (1 - gate) * upsampled


# --------------------------------------------------------------------------------------------
# Bilateral Field Adjustment (BFA): motion feature modulator (MFM)
# --------------------------------------------------------------------------------------------


class DepthwiseTokens(nn.Module):
    """Depth-wise conv over a square token grid: [B, P, C] -> [B, P, C]."""

    def __init__(self, channels: int, kernel: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, kernel, padding=kernel // 2, groups=channels)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        batch, length, channels = tokens.shape
        side = math.isqrt(length)
        grid = tokens.transpose(1, 2).reshape(batch, channels, side, side)
        return self.conv(grid).flatten(2).transpose(1, 2)


class CrossScaleChannelAttention(nn.Module):
    """CSCA (eq. 11): each scale's tokens query the channels of all scales.

    ``E_i^CA = Linear(softmax(IN(Q_i^T K / sqrt(C_sum))) V^T)`` with Q, K, V from LN, a linear
    projection and a depth-wise conv (Restormer-style transposed attention).
    """

    def __init__(self, scale_channels: list[int]):
        super().__init__()
        total = sum(scale_channels)
        self.total = total
        self.query_norms = nn.ModuleList(nn.LayerNorm(c) for c in scale_channels)
        self.queries = nn.ModuleList(
            nn.Sequential(nn.Linear(c, c, bias=False), DepthwiseTokens(c, 3))
            for c in scale_channels
        )
        self.key_value_norm = nn.LayerNorm(total)
        self.keys = nn.Sequential(nn.Linear(total, total, bias=False), DepthwiseTokens(total, 3))
        self.values = nn.Sequential(nn.Linear(total, total, bias=False), DepthwiseTokens(total, 3))
        self.outputs = nn.ModuleList(nn.Linear(c, c) for c in scale_channels)
        self.attention_norm = nn.InstanceNorm2d(1)

    def forward(self, tokens: list[torch.Tensor]) -> list[torch.Tensor]:
        """tokens E_i [B, P, C_i] -> E_i + E_i^CA, same shapes."""
        concatenated = self.key_value_norm(torch.cat(tokens, dim=-1))
        keys = self.keys(concatenated)  # [B, P, C_sum]
        values = self.values(concatenated)
        outputs = []
        for e, norm, query, out in zip(
            tokens, self.query_norms, self.queries, self.outputs, strict=True
        ):
            q = query(norm(e))  # [B, P, C_i]
            scores = q.transpose(1, 2) @ keys / math.sqrt(self.total)  # [B, C_i, C_sum]
            attention = torch.softmax(self.attention_norm(scores[:, None])[:, 0], dim=-1)
            mixed = (attention @ values.transpose(1, 2)).transpose(1, 2)  # [B, P, C_i]
            outputs.append(e + out(mixed))
        return outputs


class MultiScaleFeedForward(nn.Module):
    """MSFFN (eq. 12-13): two depth-wise paths of different kernels with recursive LN skips.

    Each path: ``CF^0 = Dconv(CF)``, ``CF^{r+1} = LN(CF + CF^r)``; the paths gate each other
    (``GELU(a) * b``, Restormer's GDFN) and a linear layer maps back to C.
    """

    def __init__(self, channels: int, config: SCNetConfig):
        super().__init__()
        hidden = int(channels * config.msffn_expansion)
        self.norm = nn.LayerNorm(channels)
        self.expand = nn.Linear(channels, 2 * hidden)
        self.paths = nn.ModuleList(DepthwiseTokens(hidden, k) for k in config.msffn_kernels)
        self.recursive_norms = nn.ModuleList(
            nn.ModuleList(nn.LayerNorm(hidden) for _ in range(config.msffn_recursions))
            for _ in config.msffn_kernels
        )
        self.project = nn.Linear(hidden, channels)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens [B, P, C] -> [B, P, C] (with the residual)."""
        partitions = self.expand(self.norm(tokens)).chunk(2, dim=-1)
        path_outputs = []
        for partition, conv, norms in zip(
            partitions, self.paths, self.recursive_norms, strict=True
        ):
            current = conv(partition)
            for norm in norms:
                current = norm(partition + current)
            path_outputs.append(current)
        return tokens + self.project(F.gelu(path_outputs[0]) * path_outputs[1])


class MotionFeatureModulator(nn.Module):
    """MFM: patch embedding of every encoder scale into P tokens, CSCA, MSFFN, patch recovery.

    Patch recovery: bilinear up-sampling to the scale's size and a 3 x 3 conv, added to the
    encoder feature (UCTransNet's reconstruction with skip).
    """

    def __init__(self, scale_channels: list[int], scale_sizes: list[int], config: SCNetConfig):
        super().__init__()
        side = math.isqrt(config.num_patches)
        self.sizes = scale_sizes
        self.embeddings = nn.ModuleList(
            nn.Conv2d(c, c, kernel_size=s // side, stride=s // side)
            for c, s in zip(scale_channels, scale_sizes, strict=True)
        )
        self.attention = CrossScaleChannelAttention(scale_channels)
        self.feed_forwards = nn.ModuleList(MultiScaleFeedForward(c, config) for c in scale_channels)
        self.recoveries = nn.ModuleList(
            nn.Conv2d(c, c, kernel_size=3, padding=1) for c in scale_channels
        )

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        """features T_i [B, S_i, S_i, C_i] -> modulated T^_i, same shapes."""
        maps = [f.permute(0, 3, 1, 2) for f in features]
        tokens = [
            embed(m).flatten(2).transpose(1, 2)
            for embed, m in zip(self.embeddings, maps, strict=True)
        ]
        tokens = [ffn(t) for ffn, t in zip(self.feed_forwards, self.attention(tokens), strict=True)]
        recovered = []
        for t, m, size, conv in zip(tokens, maps, self.sizes, self.recoveries, strict=True):
            batch, length, channels = t.shape
            side = math.isqrt(length)
            grid = t.transpose(1, 2).reshape(batch, channels, side, side)
            grid = F.interpolate(grid, size=(size, size), mode="bilinear", align_corners=False)
            recovered.append((m + conv(grid)).permute(0, 2, 3, 1))
        return recovered


class BilateralFieldAdjustment(nn.Module):
    """BFA: Swin-Unet encoder-decoder over the K x K field, MFM on skips, PCFF fusion."""

    def __init__(self, config: SCNetConfig):
        super().__init__()
        levels = len(config.encoder_depths)
        widths = [config.channels * 2**i for i in range(levels + 1)]
        sizes = [config.grid_size // 2**i for i in range(levels + 1)]
        self.encoders = nn.ModuleList(
            SpatialStage(d, widths[i], config, sizes[i])
            for i, d in enumerate(config.encoder_depths)
        )
        self.merges = nn.ModuleList(PatchMerging(widths[i]) for i in range(levels))
        self.bottleneck = SpatialStage(config.bottleneck_depth, widths[-1], config, sizes[-1])
        self.modulator = MotionFeatureModulator(widths[:levels], sizes[:levels], config)
        self.expands = nn.ModuleList(PatchExpanding(widths[i + 1]) for i in range(levels))
        self.fusions = nn.ModuleList(PositionSensitiveFusion(widths[i]) for i in range(levels))
        self.decoders = nn.ModuleList(
            SpatialStage(d, widths[i], config, sizes[i])
            for i, d in enumerate(config.encoder_depths)
        )
        self.norm = nn.LayerNorm(config.channels)

    def forward(self, field: torch.Tensor) -> torch.Tensor:
        """field [B, K, K, C] -> smoothed field [B, K, K, C] (with the residual)."""
        skips = []
        x = field
        for encoder, merge in zip(self.encoders, self.merges, strict=True):
            x = encoder(x)
            skips.append(x)
            x = merge(x)
        x = self.bottleneck(x)
        skips = self.modulator(skips)
        for level in reversed(range(len(skips))):
            x = self.fusions[level](self.expands[level](x), skips[level])
            x = self.decoders[level](x)
        return field + self.norm(x)


# --------------------------------------------------------------------------------------------
# Rectifying layer and SC-Net
# --------------------------------------------------------------------------------------------


class RectifyingLayer(nn.Module):
    """One rectifying layer h_theta_l: AFR -> BFA -> PAR -> ResBlocks -> (logit, weight)."""

    def __init__(self, config: SCNetConfig):
        super().__init__()
        self.grid_size = config.grid_size
        self.regularization = PositionAwareAttention(config.channels, config.num_heads)
        self.adjustment = BilateralFieldAdjustment(config)
        self.recovery = PositionAwareAttention(config.channels, config.num_heads)
        self.resblocks = nn.ModuleList(ResBlock(config.channels) for _ in range(config.resblocks))
        self.head = nn.Linear(config.channels, 2)
        self.detach_soft_filter = config.detach_soft_filter

    def forward(self, motion, grid_embedding, correlation, previous_logits, mask):
        """motion M^l [B, N, C], grid_embedding G [B, K*K, C], correlation S [B, K*K, N].

        Returns M^{l+1} [B, N, C], logits [B, N], regression weights [B, N].
        """
        batch, _, channels = motion.shape
        soft_filter = None
        if previous_logits is not None:
            if self.detach_soft_filter:
                previous_logits = previous_logits.detach()
            soft_filter = torch.sigmoid(previous_logits)
        field = self.regularization(grid_embedding, motion, correlation, soft_filter, mask)
        field = field.view(batch, self.grid_size, self.grid_size, channels)
        field = self.adjustment(field).reshape(batch, -1, channels)
        rectified = self.recovery(motion, field, correlation.transpose(1, 2))
        residual = rectified - motion
        for block in self.resblocks:
            residual = block(residual, mask)
        logits, regression = self.head(residual).unbind(dim=-1)
        return rectified, logits, regression


class SCNet(nn.Module):
    """SC-Net outlier rejection and essential-matrix regression.

    Call ``SCNet(config)(corr, mask=None)`` with ``corr`` [B, N, 4] normalized correspondences
    (x1, y1, x2, y2; camera coordinates or image-size normalized, roughly in [-1, 1]) and an
    optional boolean ``mask`` [B, N] (True = real correspondence) so pairs of different N
    share a batch. Returns a dict:

    - ``logits`` [B, N]: inlier logits of the last layer (> 0 means inlier).
    - ``logits_per_layer``: list of L tensors [B, N].
    - ``weights`` [B, N]: the last layer's 8-point confidences (sum to 1 over real entries).
    - ``E`` [B, 3, 3] and ``E_per_layer``: weighted 8-point essential matrices (fp32).

    Padded entries carry meaningless logits and zero weights.
    """

    def __init__(self, config: SCNetConfig | None = None):
        super().__init__()
        self.config = config or SCNetConfig()
        c = self.config.channels
        self.embed_motion = mlp([2, c // 2, c])  # F1(d)
        self.embed_position = mlp([2, c // 2, c])  # F2(x)
        self.embed_grid = mlp([2, c // 2, c])  # grid embeddings G
        self.embed_correlation = mlp([2, c // 2, c])  # F3, shared by X and Y (eq. 6)
        self.register_buffer("grid", grid_coordinates(self.config.grid_size), persistent=False)
        self.layers = nn.ModuleList(
            RectifyingLayer(self.config) for _ in range(self.config.num_layers)
        )

    @staticmethod
    def confidence(logits: torch.Tensor, regression: torch.Tensor, mask: torch.Tensor | None):
        """8-point weights: a softmax of the regression outputs, soft-masked by sigmoid(logit).

        The soft-mask softmax (MSGSA) that the paper's ablation adopts for ConvMatch.
        """
        regression = regression.float()
        if mask is not None:
            regression = regression.masked_fill(~mask, torch.finfo(regression.dtype).min)
        weights = torch.softmax(regression, dim=-1) * torch.sigmoid(logits.float())
        if mask is not None:
            weights = weights * mask
        return weights / weights.sum(dim=-1, keepdim=True).clamp(min=1e-12)

    def forward(self, corr: torch.Tensor, mask: torch.Tensor | None = None) -> dict:
        """corr [B, N, 4], mask [B, N] bool or None. See the class docstring for outputs."""
        if corr.ndim != 3 or corr.shape[-1] != 4:
            raise ValueError(f"corr must be [B, N, 4], got {list(corr.shape)}")
        if mask is not None:
            mask = mask.to(torch.bool)
            corr = corr.masked_fill(~mask[..., None], 0.0)  # padding must not carry NaN or inf
        batch = corr.shape[0]
        position = corr[..., :2]
        displacement = corr[..., 2:] - position
        motion = self.embed_motion(displacement) + self.embed_position(position)  # M^0 [B,N,C]
        grid = self.grid.to(corr.dtype)
        grid_embedding = self.embed_grid(grid).expand(batch, -1, -1)  # G [B, K*K, C]
        # S = F3(Y) F3(X)^T [B, K*K, N], shared by all heads and layers.
        correlation = self.embed_correlation(grid)[None] @ self.embed_correlation(
            position
        ).transpose(1, 2)

        logits_per_layer, essentials, weights = [], [], None
        logits = None
        for layer in self.layers:
            motion, logits, regression = layer(motion, grid_embedding, correlation, logits, mask)
            weights = self.confidence(logits, regression, mask)
            logits_per_layer.append(logits)
            essentials.append(weighted_eight_point(corr, weights))
        return {
            "logits": logits,
            "logits_per_layer": logits_per_layer,
            "weights": weights,
            "E": essentials[-1],
            "E_per_layer": essentials,
        }
