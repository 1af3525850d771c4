"""The cone network: a small dense CNN with an anchor-free head at strides 8, 16 and 32.

Backbone of strided 3x3 convolutions and CSP-style blocks, a top-down and
bottom-up feature pyramid (PAN), and one decoupled head per level (box,
objectness, classes), in the manner of YOLOX (Megvii, Apache-2.0; this is a
re-implementation in plain torch, not its code). ``forward`` returns the
raw head maps for the loss; ``decoded`` (and the ONNX export, via
``ExportWrapper``) returns the YOLOv5 layout ``[B, N, 5 + C]``: ``cx cy w h``
in input pixels, objectness and class scores after the sigmoid, so any
YOLOv5-style consumer (``avapp.pipeline.detector``) reads it.
"""

from __future__ import annotations

import torch
from torch import nn

STRIDES = (8, 16, 32)


ARCHS = ("dense", "lite")


def _act(arch: str) -> nn.Module:
    # Hard-swish on "lite": ONNX Runtime's CPU convolution fuses it (SiLU runs as two more passes
    # over every feature map), about a fifth faster with the same shape of curve.
    return nn.Hardswish(inplace=True) if arch == "lite" else nn.SiLU(inplace=True)


class ConvBN(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, k: int = 3, s: int = 1, arch: str = "dense") -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, k, s, k // 2, bias=False),
            nn.BatchNorm2d(c_out, momentum=0.03, eps=1e-3),
            _act(arch),
        )


class SeparableBN(nn.Sequential):
    """Depthwise k x k then pointwise 1 x 1, each with batch norm and activation (MobileNet's block)."""

    def __init__(self, c_in: int, c_out: int, k: int = 3, s: int = 1, arch: str = "lite") -> None:
        super().__init__(
            nn.Conv2d(c_in, c_in, k, s, k // 2, groups=c_in, bias=False),
            nn.BatchNorm2d(c_in, momentum=0.03, eps=1e-3),
            _act(arch),
            nn.Conv2d(c_in, c_out, 1, bias=False),
            nn.BatchNorm2d(c_out, momentum=0.03, eps=1e-3),
            _act(arch),
        )


def _conv(c_in: int, c_out: int, k: int, s: int, arch: str) -> nn.Module:
    """The strided and the heads' convolutions: depthwise separable on "lite", full on "dense"."""
    return SeparableBN(c_in, c_out, k, s, arch) if arch == "lite" else ConvBN(c_in, c_out, k, s, arch)


class Bottleneck(nn.Module):
    def __init__(self, c: int, arch: str = "dense") -> None:
        super().__init__()
        self.a = ConvBN(c, c, 1, arch=arch)
        self.b = ConvBN(c, c, 3, arch=arch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = x + self.b(self.a(x))
        return out


class CSP(nn.Module):
    """Cross-stage partial block: half the channels through ``n`` bottlenecks, then merged."""

    def __init__(self, c_in: int, c_out: int, n: int = 1, arch: str = "dense") -> None:
        super().__init__()
        half = c_out // 2
        self.left = ConvBN(c_in, half, 1, arch=arch)
        self.right = ConvBN(c_in, half, 1, arch=arch)
        self.blocks = nn.Sequential(*(Bottleneck(half, arch) for _ in range(n)))
        self.merge = ConvBN(2 * half, c_out, 1, arch=arch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.merge(torch.cat([self.blocks(self.left(x)), self.right(x)], dim=1))
        return out


class SPPF(nn.Module):
    def __init__(self, c: int, arch: str = "dense") -> None:
        super().__init__()
        self.reduce = ConvBN(c, c // 2, 1, arch=arch)
        self.pool = nn.MaxPool2d(5, 1, 2)
        self.merge = ConvBN(c * 2, c, 1, arch=arch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.reduce(x)
        y1 = self.pool(x)
        y2 = self.pool(y1)
        out: torch.Tensor = self.merge(torch.cat([x, y1, y2, self.pool(y2)], dim=1))
        return out


class ConeNet(nn.Module):
    """``width`` scales every channel count (1.0: about 1.2 M parameters).

    ``arch`` "dense": full 3 x 3 convolutions throughout, SiLU. "lite": the same
    layout with the strided convolutions and the heads' convolutions depthwise
    separable and hard-swish activations: about half the inference time on a CPU.
    """

    def __init__(self, num_classes: int = 1, width: float = 1.0, arch: str = "dense") -> None:
        super().__init__()
        if arch not in ARCHS:
            raise ValueError(f"network arch {arch!r}: expected one of {', '.join(ARCHS)}")

        def c(n: int) -> int:
            return max(8, round(n * width / 8) * 8)

        a = arch
        self.num_classes = num_classes
        self.width = width
        self.arch = arch
        self.stem = nn.Sequential(ConvBN(3, c(16), 3, 2, a), _conv(c(16), c(32), 3, 2, a), CSP(c(32), c(32), 1, a))
        self.down3 = nn.Sequential(_conv(c(32), c(64), 3, 2, a), CSP(c(64), c(64), 2, a))
        self.down4 = nn.Sequential(_conv(c(64), c(128), 3, 2, a), CSP(c(128), c(128), 2, a))
        self.down5 = nn.Sequential(_conv(c(128), c(192), 3, 2, a), CSP(c(192), c(192), 1, a), SPPF(c(192), a))
        n = c(64)
        self.lat5 = ConvBN(c(192), n, 1, arch=a)
        self.lat4 = ConvBN(c(128), n, 1, arch=a)
        self.lat3 = ConvBN(c(64), n, 1, arch=a)
        self.td4 = CSP(2 * n, n, 1, a)
        self.td3 = CSP(2 * n, n, 1, a)
        self.bu3 = _conv(n, n, 3, 2, a)
        self.bu4 = CSP(2 * n, n, 1, a)
        self.bu4d = _conv(n, n, 3, 2, a)
        self.bu5 = CSP(2 * n, n, 1, a)
        self.up = nn.Upsample(scale_factor=2.0, mode="nearest")
        self.heads = nn.ModuleList(Head(n, num_classes, a) for _ in STRIDES)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Per level: (B, 5 + C, H/s, W/s) of box (l, t, r, b logits), objectness and class logits."""
        x = self.stem(x)
        p3 = self.down3(x)
        p4 = self.down4(p3)
        p5 = self.down5(p4)
        l5 = self.lat5(p5)
        t4 = self.td4(torch.cat([self.up(l5), self.lat4(p4)], dim=1))
        t3 = self.td3(torch.cat([self.up(t4), self.lat3(p3)], dim=1))
        b4 = self.bu4(torch.cat([self.bu3(t3), t4], dim=1))
        b5 = self.bu5(torch.cat([self.bu4d(b4), l5], dim=1))
        return [head(f) for head, f in zip(self.heads, (t3, b4, b5), strict=True)]


class Head(nn.Module):
    def __init__(self, c: int, num_classes: int, arch: str = "dense") -> None:
        super().__init__()
        self.box_branch = nn.Sequential(_conv(c, c, 3, 1, arch), _conv(c, c, 3, 1, arch))
        self.cls_branch = nn.Sequential(_conv(c, c, 3, 1, arch))
        self.box = nn.Conv2d(c, 4, 1)
        self.obj = nn.Conv2d(c, 1, 1)
        self.cls = nn.Conv2d(c, num_classes, 1)
        assert self.obj.bias is not None and self.cls.bias is not None
        nn.init.constant_(self.obj.bias, -4.6)  # start at p(object) = 0.01 everywhere
        nn.init.constant_(self.cls.bias, -2.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b = self.box_branch(x)
        out: torch.Tensor = torch.cat([self.box(b), self.obj(b), self.cls(self.cls_branch(x))], dim=1)
        return out


def grid_points(h: int, w: int, stride: int, device: torch.device) -> torch.Tensor:
    """(h * w, 2) centres of a level's cells in input pixels."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return (torch.stack([xs, ys], dim=-1).reshape(-1, 2).float() + 0.5) * stride


def flatten(maps: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Head maps -> (B, N, 5 + C) raw values, (N, 2) points, (N,) strides over all levels."""
    raws, points, strides = [], [], []
    for m, s in zip(maps, STRIDES, strict=True):
        b, ch, h, w = m.shape
        raws.append(m.reshape(b, ch, h * w).permute(0, 2, 1))
        points.append(grid_points(h, w, s, m.device))
        strides.append(torch.full((h * w,), float(s), device=m.device))
    return torch.cat(raws, 1), torch.cat(points, 0), torch.cat(strides, 0)


def ltrb_to_xyxy(raw_box: torch.Tensor, points: torch.Tensor, strides: torch.Tensor) -> torch.Tensor:
    """Box logits -> xyxy: distances to the four sides, exp-scaled by the level's stride."""
    d = torch.exp(raw_box.clamp(max=8.0)) * strides[:, None]
    return torch.cat([points - d[..., :2], points + d[..., 2:]], dim=-1)


class ExportWrapper(nn.Module):
    """The network with its decoding: ``[B, N, 5 + C]`` (YOLOv5 layout), for ONNX."""

    def __init__(self, net: ConeNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.net(x)
        outs = []
        for m, s in zip(maps, STRIDES, strict=True):
            _, _, h, w = m.shape
            raw = m.flatten(2).permute(0, 2, 1)
            ys = torch.arange(h, dtype=torch.float32).repeat_interleave(w)
            xs = torch.arange(w, dtype=torch.float32).repeat(h)
            pts = (torch.stack([xs, ys], dim=-1) + 0.5) * s
            d = torch.exp(raw[..., :4].clamp(max=8.0)) * s
            x1y1 = pts - d[..., :2]
            x2y2 = pts + d[..., 2:]
            cxcy = (x1y1 + x2y2) / 2
            wh = x2y2 - x1y1
            outs.append(torch.cat([cxcy, wh, torch.sigmoid(raw[..., 4:])], dim=-1))
        return torch.cat(outs, dim=1)
