"""The networks: the report's CNN on the stack (`paper`) and on one slice (`paper-single`), and
`focus-volume`, a stack network that works for any number of slices at any focus distances.

Every model takes the same two inputs and gives depth in metres at the output grid:

* `stack`: float32 [B, N, 3, H, W], the slices as RGB in [0, 1] (uint8 / 255), in the order the
  sweep took them;
* `focus_distances_m`: float32 [B, N], each slice's in-focus distance in metres (inf for a
  slice focused at infinity);
* out `depth_m`: float32 [B, h, w]; `focus-volume` also `confidence` [B, h, w] in [0, 1].

`paper` and `paper-single` use a fixed N (`paper-single` the last slice, as the report's
experiment 2 did; callers hand it that slice alone) and ignore the distances.
"""

from __future__ import annotations

import torch
from torch import nn

#: Channel widths of the report's six 3x3 convolutions (the report gives no widths; these
#: keep the default model under 20 MB and a training step affordable on two CPU cores), and
#: the width of its first fully connected layer.
PAPER_WIDTHS = (16, 32, 32, 64, 64, 64)
PAPER_FC = 256

#: Model ids, as `train --model` and the ONNX metadata name them.
MODELS = ("paper", "paper-single", "focus-volume")


class PaperNet(nn.Module):
    """The report's CNN: six 3x3 convolutions with ReLU, four 2x2 max-pools (after conv 1, 2,
    4 and 6), two fully connected layers, out h x w (24 x 24 = 576 in the report). Input: the
    N slices stacked as 3N channels."""

    def __init__(self, slices: int, size=(224, 224), out=(24, 24), mean_depth_m: float = 2.0):
        super().__init__()
        self.slices, self.out = slices, tuple(out)
        w = PAPER_WIDTHS
        layers, c = [], 3 * slices
        for i, width in enumerate(w):
            layers += [nn.Conv2d(c, width, 3, padding=1), nn.ReLU(inplace=True)]
            if i in (0, 1, 3, 5):
                layers.append(nn.MaxPool2d(2))
            c = width
        self.features = nn.Sequential(*layers)
        fh, fw = size[0] // 16, size[1] // 16
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(c * fh * fw, PAPER_FC),
            nn.ReLU(inplace=True),
            nn.Linear(PAPER_FC, out[0] * out[1]),
        )
        # He initialisation (ReLU everywhere; PyTorch's default is scaled for other
        # activations and left this plain network at the mean depth for many epochs), and the
        # last layer starting at the training set's mean depth.
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)
        with torch.no_grad():
            self.head[-1].weight.mul_(0.1)
            self.head[-1].bias.fill_(mean_depth_m)

    def forward(self, stack: torch.Tensor, focus_distances_m: torch.Tensor) -> torch.Tensor:
        b, n, c, h, w = stack.shape
        # Centred input (the graph takes uint8 / 255 like every model here).
        x = self.features((stack.reshape(b, n * c, h, w) - 0.5) * 4.0)
        return self.head(x).reshape(b, *self.out)


class FocusVolumeNet(nn.Module):
    """A shared per-slice encoder; each slice's features are compared with the stack's mean
    (a differential focus volume, as DFV does) so what is scored is how much sharper a slice
    is than the others; a per-pixel score per slice, a softmax over the slices, and depth as
    the softmax-weighted in-focus distances (in inverse distance, where focus is linear).
    Confidence is the largest softmax weight. Nothing depends on N, and the distances are an
    input: any stack of any sweep fits."""

    def __init__(self, size=(224, 224), out=(24, 24), width: int = 32):
        super().__init__()
        self.size, self.out = tuple(size), tuple(out)
        w = width

        def block(i, o, stride):
            return [nn.Conv2d(i, o, 3, stride=stride, padding=1), nn.BatchNorm2d(o), nn.ReLU(inplace=True)]

        # Three stride-2 stages (224 -> 28), then one convolution without padding whose
        # kernel takes the grid to the output size exactly (28 -> 24: 5 x 5).
        enc = [-(-s // 8) for s in self.size]
        kernel = (enc[0] - self.out[0] + 1, enc[1] - self.out[1] + 1)
        if min(kernel) < 1:
            raise ValueError(f"output {out} is larger than the encoder's grid {enc} for input {size}")
        # The slice and its in-focus inverse distance (a constant plane) go in together.
        self.encoder = nn.Sequential(
            *block(4, w // 4, 2),
            *block(w // 4, w // 2, 2),
            *block(w // 2, w, 2),
            nn.Conv2d(w, w, kernel),
            nn.BatchNorm2d(w),
            nn.ReLU(inplace=True),
        )
        self.score = nn.Sequential(
            nn.Conv2d(2 * w, w, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(w, 1, 1)
        )

    def forward(self, stack: torch.Tensor, focus_distances_m: torch.Tensor):
        b, n = stack.shape[0], stack.shape[1]
        h, w = self.size
        inv = 1.0 / focus_distances_m.clamp(min=1e-3)  # 0 at infinity
        plane = inv.reshape(b, n, 1, 1, 1).expand(b, n, 1, h, w)
        x = torch.cat([stack, plane], dim=2).reshape(b * n, 4, h, w)
        f = self.encoder(x)
        c = f.shape[1]
        f = f.reshape(b, n, c, *self.out)
        diff = f - f.mean(dim=1, keepdim=True)
        s = self.score(torch.cat([f, diff], dim=2).reshape(b * n, 2 * c, *self.out))
        p = torch.softmax(s.reshape(b, n, *self.out), dim=1)
        inv_depth = (p * inv.reshape(b, n, 1, 1)).sum(dim=1)
        depth = 1.0 / inv_depth.clamp(min=1e-2)
        return depth, p.max(dim=1).values


def build(model: str, slices: int, size=(224, 224), out=(24, 24), mean_depth_m: float = 2.0) -> nn.Module:
    """A fresh model by id."""
    if model == "paper":
        return PaperNet(slices, size, out, mean_depth_m)
    if model == "paper-single":
        return PaperNet(1, size, out, mean_depth_m)
    if model == "focus-volume":
        return FocusVolumeNet(size, out)
    raise ValueError(f"model is {model!r}; use one of {', '.join(MODELS)}")


def select(model: str, stack: torch.Tensor, focus_distances_m: torch.Tensor):
    """The inputs a model takes from a whole stack: `paper-single` the last slice."""
    if model == "paper-single":
        return stack[:, -1:], focus_distances_m[:, -1:]
    return stack, focus_distances_m


def predict(net: nn.Module, model: str, stack: torch.Tensor, focus_distances_m: torch.Tensor):
    """(depth_m, confidence or None) of a batch of whole stacks."""
    out = net(*select(model, stack, focus_distances_m))
    if isinstance(out, tuple):
        return out
    return out, None
