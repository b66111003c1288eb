"""Transformer building blocks shared by the model's modules (plain torch)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class Attention(nn.Module):
    """Multi-head attention with an explicit boolean mask and optional cached keys/values.

    :param width: model width D.
    :param heads: attention heads (D must be a multiple).
    """

    def __init__(self, width: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.dropout = dropout

    def forward(
        self,
        x: torch.Tensor,
        mask: torch.Tensor | None = None,
        past: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """Attend from ``x`` to the cached keys/values followed by ``x``'s own.

        :param x: (B, N, D) queries (and new keys/values).
        :param mask: (B or 1, N, M) bool, True = may attend; M = cached + N keys. None = full.
        :param past: cached (keys, values), each (B, heads, M - N, D / heads).
        :return: (B, N, D) output and the (keys, values) of all M positions.
        """
        b, n, d = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        if past is not None:
            k = torch.cat([past[0], k], dim=2)
            v = torch.cat([past[1], v], dim=2)
        attn_mask = None if mask is None else mask[:, None]
        drop = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=drop)
        return self.proj(out.transpose(1, 2).reshape(b, n, d)), (k, v)


class Block(nn.Module):
    """Pre-norm transformer block: masked attention then a 4x MLP."""

    def __init__(self, width: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.attn = Attention(width, heads, dropout)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, 4 * width), nn.GELU(), nn.Dropout(dropout), nn.Linear(4 * width, width)
        )

    def forward(
        self,
        x: torch.Tensor,
        mask: torch.Tensor | None = None,
        past: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        h, kv = self.attn(self.norm1(x), mask, past)
        x = x + h
        return x + self.mlp(self.norm2(x)), kv


def sincos_2d(rows: int, cols: int, dim: int, device: torch.device | None = None) -> torch.Tensor:
    """Fixed 2D sine-cosine position codes of cell centres in normalised [0, 1] coordinates.

    Grids of any size share one code space, so a 1x1 and an 8x8 scale of the same image line up.

    :return: (rows * cols, dim) float32, row-major.
    """
    if dim % 4:
        raise ValueError(f"sincos_2d needs dim divisible by 4, got {dim}")
    y = (torch.arange(rows, device=device, dtype=torch.float32) + 0.5) / rows
    x = (torch.arange(cols, device=device, dtype=torch.float32) + 0.5) / cols
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    steps = torch.arange(dim // 4, device=device, dtype=torch.float32)
    freqs = 8 * math.pi * torch.exp(steps * (-math.log(100.0) / (dim // 4)))

    def code(t: torch.Tensor) -> torch.Tensor:
        angles = t.reshape(-1, 1) * freqs
        return torch.cat([angles.sin(), angles.cos()], dim=1)

    return torch.cat([code(yy), code(xx)], dim=1)


def sincos_1d(length: int, dim: int, device: torch.device | None = None) -> torch.Tensor:
    """Fixed 1D sine-cosine position codes (Vaswani et al.): (length, dim) float32, dim even."""
    pos = torch.arange(length, device=device, dtype=torch.float32)[:, None]
    steps = torch.arange(0, dim, 2, device=device, dtype=torch.float32)
    freqs = torch.exp(steps * (-math.log(10000.0) / dim))
    out = torch.zeros(length, dim, device=device)
    out[:, 0::2] = torch.sin(pos * freqs)
    out[:, 1::2] = torch.cos(pos * freqs[: dim // 2])
    return out
