"""SalsaNext (Cortinhal et al. 2020) with the official module names, a width option and the
paper's learned-reflectivity head.

The layer structure follows the official ``SalsaNext.py`` exactly, so a state_dict saved by the
official code (width 32) loads here. ``width`` scales every channel count (32 = official).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ResContextBlock(nn.Module):
    """1x1 conv shortcut plus two 3x3 convs (the second dilated), added."""

    def __init__(self, in_filters: int, out_filters: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_filters, out_filters, kernel_size=(1, 1), stride=1)
        self.act1 = nn.LeakyReLU()
        self.conv2 = nn.Conv2d(out_filters, out_filters, (3, 3), padding=1)
        self.act2 = nn.LeakyReLU()
        self.bn1 = nn.BatchNorm2d(out_filters)
        self.conv3 = nn.Conv2d(out_filters, out_filters, (3, 3), dilation=2, padding=2)
        self.act3 = nn.LeakyReLU()
        self.bn2 = nn.BatchNorm2d(out_filters)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = self.act1(self.conv1(x))
        res = self.bn1(self.act2(self.conv2(shortcut)))
        res = self.bn2(self.act3(self.conv3(res)))
        return shortcut + res


class ResBlock(nn.Module):
    """Encoder block: three convs of growing receptive field, concatenated and fused, plus a
    shortcut; then dropout and 3x3 average pooling (stride 2) unless ``pooling`` is off.

    Returns (pooled, unpooled) with pooling, the (dropped-out) features without.
    """

    def __init__(self, in_filters: int, out_filters: int, dropout_rate: float, kernel_size=(3, 3), stride: int = 1,
                 pooling: bool = True, drop_out: bool = True) -> None:
        super().__init__()
        self.pooling = pooling
        self.drop_out = drop_out
        self.conv1 = nn.Conv2d(in_filters, out_filters, kernel_size=(1, 1), stride=stride)
        self.act1 = nn.LeakyReLU()
        self.conv2 = nn.Conv2d(in_filters, out_filters, kernel_size=(3, 3), padding=1)
        self.act2 = nn.LeakyReLU()
        self.bn1 = nn.BatchNorm2d(out_filters)
        self.conv3 = nn.Conv2d(out_filters, out_filters, kernel_size=(3, 3), dilation=2, padding=2)
        self.act3 = nn.LeakyReLU()
        self.bn2 = nn.BatchNorm2d(out_filters)
        self.conv4 = nn.Conv2d(out_filters, out_filters, kernel_size=(2, 2), dilation=2, padding=1)
        self.act4 = nn.LeakyReLU()
        self.bn3 = nn.BatchNorm2d(out_filters)
        self.conv5 = nn.Conv2d(out_filters * 3, out_filters, kernel_size=(1, 1))
        self.act5 = nn.LeakyReLU()
        self.bn4 = nn.BatchNorm2d(out_filters)
        self.dropout = nn.Dropout2d(p=dropout_rate)
        if pooling:
            self.pool = nn.AvgPool2d(kernel_size=kernel_size, stride=2, padding=1)

    def forward(self, x: torch.Tensor):
        shortcut = self.act1(self.conv1(x))
        res1 = self.bn1(self.act2(self.conv2(x)))
        res2 = self.bn2(self.act3(self.conv3(res1)))
        res3 = self.bn3(self.act4(self.conv4(res2)))
        res = self.bn4(self.act5(self.conv5(torch.cat((res1, res2, res3), dim=1))))
        res = shortcut + res
        out = self.dropout(res) if self.drop_out else res
        if self.pooling:
            return self.pool(out), res
        return out


class UpBlock(nn.Module):
    """Decoder block: pixel shuffle (x2), concatenation with the skip features, three convs fused."""

    def __init__(self, in_filters: int, out_filters: int, dropout_rate: float, drop_out: bool = True) -> None:
        super().__init__()
        self.drop_out = drop_out
        self.in_filters = in_filters
        self.out_filters = out_filters
        self.dropout1 = nn.Dropout2d(p=dropout_rate)
        self.dropout2 = nn.Dropout2d(p=dropout_rate)
        self.conv1 = nn.Conv2d(in_filters // 4 + 2 * out_filters, out_filters, (3, 3), padding=1)
        self.act1 = nn.LeakyReLU()
        self.bn1 = nn.BatchNorm2d(out_filters)
        self.conv2 = nn.Conv2d(out_filters, out_filters, (3, 3), dilation=2, padding=2)
        self.act2 = nn.LeakyReLU()
        self.bn2 = nn.BatchNorm2d(out_filters)
        self.conv3 = nn.Conv2d(out_filters, out_filters, (2, 2), dilation=2, padding=1)
        self.act3 = nn.LeakyReLU()
        self.bn3 = nn.BatchNorm2d(out_filters)
        self.conv4 = nn.Conv2d(out_filters * 3, out_filters, kernel_size=(1, 1))
        self.act4 = nn.LeakyReLU()
        self.bn4 = nn.BatchNorm2d(out_filters)
        self.dropout3 = nn.Dropout2d(p=dropout_rate)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        up = F.pixel_shuffle(x, 2)
        if self.drop_out:
            up = self.dropout1(up)
        up = torch.cat((up, skip), dim=1)
        if self.drop_out:
            up = self.dropout2(up)
        e1 = self.bn1(self.act1(self.conv1(up)))
        e2 = self.bn2(self.act2(self.conv2(e1)))
        e3 = self.bn3(self.act3(self.conv3(e2)))
        e = self.bn4(self.act4(self.conv4(torch.cat((e1, e2, e3), dim=1))))
        return self.dropout3(e) if self.drop_out else e


class _ConvBlock(nn.Sequential):
    """3x3 conv, LeakyReLU, batch norm (the learned-reflectivity branch's unit)."""

    def __init__(self, in_filters: int, out_filters: int) -> None:
        super().__init__(nn.Conv2d(in_filters, out_filters, (3, 3), padding=1), nn.LeakyReLU(),
                         nn.BatchNorm2d(out_filters))


class SalsaNext(nn.Module):
    """SalsaNext on (B, in_channels, H, W) range images, H and W divisible by 16.

    Args:
        num_classes: output classes (training ids, the ignored 0 included).
        in_channels: input channels (5 for rxyzi / rxyzn, 7 for rxyzirn).
        width: base channel count; 32 is the official network (6,711,572 parameters for 5
            inputs and 20 classes), 8 a quarter of it.
        reflectivity_head: add the paper's learned-reflectivity branch (configuration
            ``rxyzi_gau``): three conv blocks on the raw inputs predict calibrated reflectivity
            (``reflHead``), and their features are concatenated with the first context block's
            and fused back to ``width`` channels (``reflFuse``), so the rest stays official.

    ``forward`` returns logits (B, num_classes, H, W) (the official code returns their softmax);
    with ``reflectivity_head`` and ``return_reflectivity=True`` also the predicted reflectivity
    (B, 1, H, W).
    """

    def __init__(self, num_classes: int = 20, in_channels: int = 5, width: int = 32,
                 reflectivity_head: bool = False) -> None:
        super().__init__()
        assert width >= 4 and width % 4 == 0, "width must be a positive multiple of 4 (pixel shuffle)"
        w = width
        self.nclasses = num_classes
        self.in_channels = in_channels
        self.width = width
        self.downCntx = ResContextBlock(in_channels, w)
        self.downCntx2 = ResContextBlock(w, w)
        self.downCntx3 = ResContextBlock(w, w)
        self.resBlock1 = ResBlock(w, 2 * w, 0.2, pooling=True, drop_out=False)
        self.resBlock2 = ResBlock(2 * w, 4 * w, 0.2, pooling=True)
        self.resBlock3 = ResBlock(4 * w, 8 * w, 0.2, pooling=True)
        self.resBlock4 = ResBlock(8 * w, 8 * w, 0.2, pooling=True)
        self.resBlock5 = ResBlock(8 * w, 8 * w, 0.2, pooling=False)
        self.upBlock1 = UpBlock(8 * w, 4 * w, 0.2)
        self.upBlock2 = UpBlock(4 * w, 4 * w, 0.2)
        self.upBlock3 = UpBlock(4 * w, 2 * w, 0.2)
        self.upBlock4 = UpBlock(2 * w, w, 0.2, drop_out=False)
        self.logits = nn.Conv2d(w, num_classes, kernel_size=(1, 1))
        self.reflectivity_head = reflectivity_head
        if reflectivity_head:
            self.reflBranch = nn.Sequential(_ConvBlock(in_channels, w), _ConvBlock(w, w), _ConvBlock(w, w))
            self.reflHead = nn.Conv2d(w, 1, kernel_size=(1, 1))
            self.reflFuse = nn.Conv2d(2 * w, w, kernel_size=(1, 1))

    def forward(self, x: torch.Tensor, return_reflectivity: bool = False):
        feat = self.downCntx(x)
        refl = None
        if self.reflectivity_head:
            aux = self.reflBranch(x)
            refl = self.reflHead(aux)
            feat = self.reflFuse(torch.cat((feat, aux), dim=1))
        feat = self.downCntx3(self.downCntx2(feat))
        down0c, down0b = self.resBlock1(feat)
        down1c, down1b = self.resBlock2(down0c)
        down2c, down2b = self.resBlock3(down1c)
        down3c, down3b = self.resBlock4(down2c)
        down5c = self.resBlock5(down3c)
        up4e = self.upBlock1(down5c, down3b)
        up3e = self.upBlock2(up4e, down2b)
        up2e = self.upBlock3(up3e, down1b)
        up1e = self.upBlock4(up2e, down0b)
        logits = self.logits(up1e)
        if return_reflectivity:
            return logits, refl
        return logits


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
