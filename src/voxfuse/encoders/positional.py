"""NeRF positional encoding."""

from __future__ import annotations

import math

import torch


def positional_encoding(x: torch.Tensor, n_freqs: int, include_input: bool = True) -> torch.Tensor:
    """``gamma(p) = (p, sin(2^k pi p), cos(2^k pi p))_{k < L}`` per component.

    ``[n, D] -> [n, D (1 + 2L)]`` (without the input: ``[n, 2 D L]``). Example: p = 0.5, L = 1 gives
    (0.5, sin(pi/2), cos(pi/2)) = (0.5, 1, 0).
    """
    freqs = (2.0 ** torch.arange(n_freqs, dtype=x.dtype)) * math.pi
    xb = x[..., None] * freqs  # [n, D, L]
    enc = torch.cat([torch.sin(xb), torch.cos(xb)], dim=-1).flatten(-2)
    return torch.cat([x, enc], dim=-1) if include_input else enc


def encoded_size(dim: int, n_freqs: int, include_input: bool = True) -> int:
    return dim * (2 * n_freqs + int(include_input))
