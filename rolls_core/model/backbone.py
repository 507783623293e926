"""Dense 2D encoder-decoder run on each TPV plane (UNO-decoder style: strided conv encoder,
upsampling decoder with additive skips)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn



def conv_bn_relu(c_in: int, c_out: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    """``kernel x kernel`` conv (no bias: BatchNorm follows) + BatchNorm + ReLU."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
                         nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class PlaneUNet(nn.Module):
    """``[B, c_in, H, W] -> [B, c_out, H, W]`` for any H, W >= 1 (odd sizes included).

    Encoder: a stem at stride 1 with ``widths[0]`` channels, then per further width one
    stride-2 conv and one 3x3 conv (strides 2, 4, ...). Decoder: from the deepest level, a 1x1
    conv to the next shallower width, nearest upsampling to the skip's exact size (bilinear
    costs several times more on CPU), add the skip, a 3x3 conv; finally a 1x1 conv to ``c_out`` (no activation: the TPV feature T).
    """

    def __init__(self, c_in: int, widths: tuple[int, ...], c_out: int):
        super().__init__()
        widths = tuple(int(w) for w in widths)
        self.stem = conv_bn_relu(c_in, widths[0])
        self.down = nn.ModuleList(nn.Sequential(conv_bn_relu(a, b, stride=2), conv_bn_relu(b, b))
                                  for a, b in zip(widths[:-1], widths[1:]))
        self.lateral = nn.ModuleList(nn.Conv2d(b, a, 1, bias=False) for a, b in zip(widths[:-1], widths[1:]))
        self.fuse = nn.ModuleList(conv_bn_relu(a, a) for a in widths[:-1])
        self.out = nn.Conv2d(widths[0], c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = [self.stem(x)]
        for down in self.down:
            skips.append(down(skips[-1]))
        y = skips[-1]
        for i in reversed(range(len(self.down))):
            skip = skips[i]
            y = F.interpolate(self.lateral[i](y), size=skip.shape[-2:], mode="nearest")
            y = self.fuse[i](y + skip)
        return self.out(y)
