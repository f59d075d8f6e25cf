"""A convolutional GRU cell (as OpenCOOD's ConvGRUCell): the gates and the candidate are 2-D convolutions."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["ConvGRUCell"]


class ConvGRUCell(nn.Module):
    """One ConvGRU step: ``h' = (1 - z) * h + z * tanh(W_c [x, r * h])`` with ``[r, z] = sigmoid(W_g [x, h])``.

    ``W_g`` is one Conv2d(input + hidden -> 2 * hidden) giving the reset then the update gate, ``W_c`` a
    Conv2d(input + hidden -> hidden); both with bias and 'same' padding.
    """

    def __init__(self, input_channels: int, hidden_channels: int, kernel_size: int = 3):
        super().__init__()
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd, got {kernel_size}")
        self.hidden_channels = hidden_channels
        both = input_channels + hidden_channels
        self.gates = nn.Conv2d(both, 2 * hidden_channels, kernel_size, padding=kernel_size // 2)
        self.candidate = nn.Conv2d(both, hidden_channels, kernel_size, padding=kernel_size // 2)

    def forward(self, inputs: torch.Tensor, hidden: torch.Tensor) -> torch.Tensor:
        """(N, input, H, W), (N, hidden, H, W) -> the next hidden state (N, hidden, H, W)."""
        reset, update = torch.sigmoid(self.gates(torch.cat([inputs, hidden], dim=1))).chunk(2, dim=1)
        candidate = torch.tanh(self.candidate(torch.cat([inputs, reset * hidden], dim=1)))
        return hidden + update * (candidate - hidden)
