"""The BEV backbone of PointPillars / OpenCOOD (a pyramid of strided conv blocks, each upsampled to a
common resolution and concatenated), the shrink header, and the channel compressor used for bandwidth."""

from __future__ import annotations

import torch
from torch import nn

from perception.models.config import BackboneConfig

__all__ = ["BEVBackbone", "ShrinkHeader", "ChannelCompressor"]


def _conv_bn_relu(cin: int, cout: int, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01), nn.ReLU()]


class BEVBackbone(nn.Module):
    """Blocks of ``ZeroPad(1) + Conv3x3(stride) + BN + ReLU`` then ``layer_nums`` x ``Conv3x3 + BN + ReLU``;
    each block's output goes through ``ConvTranspose2d(kernel = stride) + BN + ReLU`` and all are
    concatenated. ``stages`` and ``decode`` split the two halves, for models that fuse every stage."""

    def __init__(self, in_channels: int, config: BackboneConfig):
        super().__init__()
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        channels = in_channels
        for layers, stride, filters, up_stride, up_filters in zip(
                config.layer_nums, config.layer_strides, config.num_filters, config.upsample_strides,
                config.num_upsample_filters, strict=True):
            block = _conv_bn_relu(channels, filters, stride)
            for _ in range(layers):
                block += _conv_bn_relu(filters, filters)
            self.blocks.append(nn.Sequential(*block))
            self.deblocks.append(nn.Sequential(
                nn.ConvTranspose2d(filters, up_filters, up_stride, stride=up_stride, bias=False),
                nn.BatchNorm2d(up_filters, eps=1e-3, momentum=0.01), nn.ReLU()))
            channels = filters
        self.stage_channels = tuple(config.num_filters)
        self.out_channels = config.out_channels

    def stages(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Output of every block, finest first."""
        out = []
        for block in self.blocks:
            x = block(x)
            out.append(x)
        return out

    def decode(self, stages: list[torch.Tensor]) -> torch.Tensor:
        """Upsample every stage to the common resolution and concatenate."""
        return torch.cat([deblock(s) for deblock, s in zip(self.deblocks, stages, strict=True)], dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.stages(x))


class ShrinkHeader(nn.Module):
    """Conv(kernel, stride; C_in -> C, bias) + ReLU + Conv3x3(C -> C, bias) + ReLU (OpenCOOD's DoubleConv):
    with kernel 1 F-Cooper's and AdaFusion's reduction of the 384-channel backbone output to 256 channels;
    with kernel 3 and stride 2, V2VNet's and V2X-ViT's, which also halves the resolution."""

    def __init__(self, in_channels: int, channels: int, kernel_size: int = 1, stride: int = 1):
        super().__init__()
        self.layers = nn.Sequential(nn.Conv2d(in_channels, channels, kernel_size, stride, padding=kernel_size // 2),
                                    nn.ReLU(), nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU())
        self.out_channels = channels
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class ChannelCompressor(nn.Module):
    """A learned 1x1 encoder (C -> C / ratio) the sender applies before transmitting and a 1x1 decoder
    (C / ratio -> C) the receiver applies after; each with BN and ReLU."""

    def __init__(self, channels: int, ratio: int):
        super().__init__()
        if ratio < 1 or channels % ratio:
            raise ValueError(f"compression ratio must divide the {channels} channels, got {ratio}")
        self.encoder = nn.Sequential(nn.Conv2d(channels, channels // ratio, 1, bias=False),
                                     nn.BatchNorm2d(channels // ratio, eps=1e-3, momentum=0.01), nn.ReLU())
        self.decoder = nn.Sequential(nn.Conv2d(channels // ratio, channels, 1, bias=False),
                                     nn.BatchNorm2d(channels, eps=1e-3, momentum=0.01), nn.ReLU())
        self.sent_channels = channels // ratio

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x))
