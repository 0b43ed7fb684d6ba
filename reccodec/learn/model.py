"""RecNet (Stathoulopoulos et al.): encoder, decoder and siamese tail, Table I of the paper.

Shapes (the ``kitti`` variant)::

    range image 1×64×900 ──encoder──▶ latent β 256×1×64 ──decoder──▶ 2×64×900
                                                                     (range, validity logit)

Padding choice. Table I's kernels without padding give 256×1×65; layer 4's kernel is widened
from (2,12) to (2,13) so the encoder gives exactly 256×1×64 with no padding at all. The
decoder mirrors every layer with ConvTranspose2d and the ``output_padding`` that restores
the encoder's input size exactly (heights 1→3→6→14→30→64, widths 64→…→102→215→443→900).

The ``mini`` variant (32-row sensors, the paper's LTU OS1-32 at 32×450) drops the last two
encoder and decoder layers: 1×32×450 → 128×1×32 (kernel widths re-chosen so the shapes hold).

Every layer is followed by PReLU except the last of each leg; BatchNorm follows every other
conv. The decoder's second output channel is a validity logit that marks no-return pixels.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["RecNet", "Encoder", "Decoder", "Tail", "DescriptorHead", "DescriptorTail", "VARIANTS", "build_model", "normalize_range", "denormalize_range"]

# (stride, features, kernel) per encoder layer.
VARIANTS: dict[str, dict] = {
    "kitti": {
        "input": (64, 900),
        "layers": [
            ((2, 2), 16, (5, 15)),
            ((2, 2), 16, (3, 15)),
            ((2, 2), 32, (3, 13)),
            ((2, 1), 32, (2, 13)),  # Table I says (2,12); (2,13) makes the latent exactly 64 wide
            ((2, 1), 64, (2, 9)),
            ((1, 1), 64, (1, 7)),
            ((1, 1), 128, (1, 5)),
            ((1, 1), 128, (1, 5)),
            ((1, 1), 256, (1, 3)),
            ((1, 1), 256, (1, 3)),
        ],
        "latent": (256, 1, 64),
    },
    "mini": {
        "input": (32, 450),
        "layers": [
            ((2, 2), 16, (4, 15)),
            ((2, 2), 16, (3, 15)),
            ((2, 2), 32, (3, 13)),
            ((2, 1), 32, (3, 6)),
            ((1, 1), 64, (1, 4)),
            ((1, 1), 64, (1, 3)),
            ((1, 1), 128, (1, 3)),
            ((1, 1), 128, (1, 2)),
        ],
        "latent": (128, 1, 32),
    },
}
# the mini's strides and kernels with twice its features (the last layer keeps the 128x32 latent)
VARIANTS["mini-wide"] = {
    "input": VARIANTS["mini"]["input"],
    "layers": [(s, f * 2 if i < 7 else f, k) for i, (s, f, k) in enumerate(VARIANTS["mini"]["layers"])],
    "latent": VARIANTS["mini"]["latent"],
}
# the mini with a latent twice as wide (128x64: one column per 7 image columns, 5.6 degrees of
# azimuth, as the kitti variant's), the third layer's width stride moved into longer kernels
VARIANTS["mini-fine"] = {
    "input": (32, 450),
    "layers": [
        ((2, 2), 16, (4, 15)),
        ((2, 2), 16, (3, 15)),
        ((2, 1), 32, (3, 13)),
        ((2, 1), 32, (3, 9)),
        ((1, 1), 64, (1, 7)),
        ((1, 1), 64, (1, 5)),
        ((1, 1), 128, (1, 5)),
        ((1, 1), 128, (1, 5)),
    ],
    "latent": (128, 1, 64),
}

R_MAX = 120.0
_LOG_RMAX = math.log1p(R_MAX)


def normalize_range(r: torch.Tensor) -> torch.Tensor:
    """Log range scaled to [0, 1]: log(1 + r)/log(1 + 120 m); no return stays 0.

    Log spacing gives near points (most of a scan) finer resolution than far ones.
    """
    return torch.log1p(r.clamp(0, R_MAX)) / _LOG_RMAX


def denormalize_range(x: torch.Tensor) -> torch.Tensor:
    return torch.expm1(x.clamp(0, 1) * _LOG_RMAX)


def _out_size(n: int, k: int, s: int) -> int:
    return (n - k) // s + 1


class Encoder(nn.Module):
    def __init__(self, layers):
        super().__init__()
        mods: list[nn.Module] = []
        cin = 1
        for i, (stride, cout, kernel) in enumerate(layers):
            mods.append(nn.Conv2d(cin, cout, kernel, stride))
            last = i == len(layers) - 1
            if not last:
                if i % 2 == 1:
                    mods.append(nn.BatchNorm2d(cout))
                mods.append(nn.PReLU(cout))
            cin = cout
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class Decoder(nn.Module):
    def __init__(self, layers, input_hw):
        super().__init__()
        # encoder sizes per layer, to choose output_padding that inverts each conv exactly
        sizes = [tuple(input_hw)]
        for stride, _, kernel in layers:
            h, w = sizes[-1]
            sizes.append((_out_size(h, kernel[0], stride[0]), _out_size(w, kernel[1], stride[1])))
        mods: list[nn.Module] = []
        n = len(layers)
        for j, i in enumerate(reversed(range(n))):
            stride, cout, kernel = layers[i]
            cin = cout
            cnext = 2 if i == 0 else layers[i - 1][1]
            (h_in, w_in), (h_out, w_out) = sizes[i + 1], sizes[i]
            op = (
                h_out - ((h_in - 1) * stride[0] + kernel[0]),
                w_out - ((w_in - 1) * stride[1] + kernel[1]),
            )
            mods.append(nn.ConvTranspose2d(cin, cnext, kernel, stride, output_padding=op))
            if i != 0:
                if j % 2 == 1:
                    mods.append(nn.BatchNorm2d(cnext))
                mods.append(nn.PReLU(cnext))
        self.net = nn.Sequential(*mods)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)


class Tail(nn.Module):
    """Siamese similarity head: ĉ = σ(f(|β1 − β2|)) ∈ [0, 1].

    The delta layer takes |β1 − β2| (symmetric in its arguments), seen as a 1×C×W image
    (1×256×64 for ``kitti``). Conv (5,5)/32/(9,9) → Conv (3,3)/64/(5,5) → Conv (1,1)/128/(3,3),
    each padded by half its kernel (Table I's 32×50×50 shapes do not follow from a 256×64
    input; with this padding they are 32×52×13, 64×18×5, 128×18×5), then a dense layer.
    """

    def __init__(self, latent_shape):
        super().__init__()
        c, _, w = latent_shape
        self.net = nn.Sequential(
            nn.Conv2d(1, 32, 9, 5, padding=4), nn.PReLU(32),
            nn.Conv2d(32, 64, 5, 3, padding=2), nn.BatchNorm2d(64), nn.PReLU(64),
            nn.Conv2d(64, 128, 3, 1, padding=1), nn.PReLU(128),
        )
        h1, w1 = (c + 8 - 9) // 5 + 1, (w + 8 - 9) // 5 + 1
        h2, w2 = (h1 + 4 - 5) // 3 + 1, (w1 + 4 - 5) // 3 + 1
        self.dense = nn.Linear(128 * h2 * w2, 1)

    def forward(self, b1: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
        d = (b1 - b2).abs().flatten(1, 2).unsqueeze(1)  # B×1×C×W
        return torch.sigmoid(self.dense(self.net(d).flatten(1))).squeeze(1)


class DescriptorHead(nn.Module):
    """Global place descriptor H(β) of a latent β (C×W): the unit vector that the learned
    prefilter compares by cosine.

    Channels standardised by fixed training statistics → per-column Conv1d (1, k, k, 1; ReLU
    between) → generalized-mean (learned p) and mean over the W columns → dense → L2 norm.
    Pooling over columns makes it insensitive to small yaw changes (column shifts); larger
    ones are covered by the query's yaw rolls, the maximum over rolls being taken.
    """

    def __init__(self, channels: int, hidden: int = 256, dim: int = 256, kernel: int = 3):
        super().__init__()
        self.register_buffer("mu", torch.zeros(channels))
        self.register_buffer("sd", torch.ones(channels))
        pad = kernel // 2
        self.f = nn.Sequential(
            nn.Conv1d(channels, hidden, 1), nn.ReLU(),
            nn.Conv1d(hidden, hidden, kernel, padding=pad), nn.ReLU(),
            nn.Conv1d(hidden, hidden, kernel, padding=pad), nn.ReLU(),
            nn.Conv1d(hidden, dim, 1),
        )
        self.p = nn.Parameter(torch.tensor(3.0))
        self.fc = nn.Linear(2 * dim, dim)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """B×C×W (or B×C×1×W) latents → B×D unit descriptors."""
        if z.dim() == 4:
            z = z[:, :, 0]
        x = self.f((z - self.mu[:, None]) / self.sd[:, None])
        gem = x.clamp_min(1e-6).pow(self.p).mean(-1).pow(1.0 / self.p)
        return nn.functional.normalize(self.fc(torch.cat([gem, x.mean(-1)], 1)), dim=1)


class DescriptorTail(nn.Module):
    """Siamese tail on learned descriptors: ĉ = σ(a·⟨H(β1), H(β2)⟩ + b), a drop-in for
    :class:`Tail` (Sec. III-D scores two latents). ``a``, ``b`` are calibrated so that ĉ
    tracks exp(−d/m) of the place loss (ĉ = 0.75 ≈ 3 m at m = 10 m)."""

    def __init__(self, head: DescriptorHead, a: float = 10.0, b: float = -5.0):
        super().__init__()
        self.head = head
        self.register_buffer("calib", torch.tensor([float(a), float(b)]))

    def embed(self, z: torch.Tensor) -> torch.Tensor:
        return self.head(z)

    def score(self, cos: torch.Tensor) -> torch.Tensor:
        """ĉ of descriptor cosines."""
        return torch.sigmoid(self.calib[0] * cos + self.calib[1])

    def forward(self, b1: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
        return self.score((self.embed(b1) * self.embed(b2)).sum(1))


class RecNet(nn.Module):
    def __init__(self, variant: str = "kitti"):
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"unknown RecNet variant {variant!r}")
        cfg = VARIANTS[variant]
        self.variant = variant
        self.input_hw = cfg["input"]
        self.latent_shape = cfg["latent"]
        self.encoder = Encoder(cfg["layers"])
        self.decoder = Decoder(cfg["layers"], cfg["input"])
        self.tail = Tail(cfg["latent"])

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """B×1×H×W normalized range → B×C×1×W' latent."""
        return self.encoder(x)

    def decode(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Latent → (normalized range B×H×W, validity logit B×H×W)."""
        y = self.decoder(z)
        return y[:, 0], y[:, 1]

    def similarity(self, z1: torch.Tensor, z2: torch.Tensor) -> torch.Tensor:
        return self.tail(z1, z2)


def build_model(variant: str = "kitti") -> RecNet:
    return RecNet(variant)
