"""Saliency for the published comparisons (paper Table IV) and the attention figure: FullGrad, and
RoboSaGA's saliency-guided augmentation with its random backgrounds.

FullGrad (Srinivas and Fleuret 2019), in the form RoboSaGA uses (its `fullgrad.py`): for a network
f and an input x (B, C, H, W), the scalar is the sum of f's outputs (RoboSaGA: the visual encoder's
features, the network in eval mode). Full-gradient completeness says

    sum(f(x)) = sum(x * df/dx) + sum over layers l of sum(g_l * b_l)

where b_l is layer l's bias (a BatchNorm's effective one: beta - mean * gamma / sqrt(var + eps))
and g_l the gradient at that layer's output. The map is the input term plus every convolutional
layer's bias term, each made absolute, min-max rescaled per image, summed over channels and
(for the layers) bilinearly resized to H x W:

    M = post(|x * df/dx|).sum(C) + sum_conv resize(post(|g_l * b_l|).sum(C_l))

RoboSaGA (Zhuang et al. 2024): M rescaled to [0, 1] per image and capped at `cap` (0.8); a share
(0.5) of each batch's frames is replaced by x * M + bg * (1 - M), bg a random background rotated by
a random angle and shifted in brightness by up to +-0.1, after a warm-up share of training.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from common.encoders import IMAGENET_MEAN, IMAGENET_STD
from common.scenes import TEXTURE_KINDS, Texture

BIAS_LAYERS = (nn.Conv2d, nn.Linear, nn.BatchNorm2d)


def effective_bias(module: nn.Module) -> torch.Tensor | None:
    """The bias a layer adds to its output: a BatchNorm's in eval mode is beta - mean * gamma / sqrt(var + eps)."""
    if isinstance(module, nn.BatchNorm2d):
        scale = module.weight / torch.sqrt(module.running_var + module.eps)
        return module.bias - module.running_mean * scale
    return module.bias


def full_gradients(model: nn.Module, x: torch.Tensor):
    """(sum of the outputs (scalar), x * df/dx (B, C, H, W), [(g_l * b_l) per bias layer, in forward order])
    with the model in eval mode. Each layer's output is caught by a forward hook (and passed on as a copy,
    so that an in-place activation after it cannot change what the gradient is taken at)."""
    was_training = model.training
    model.eval()
    caught: list[tuple[torch.Tensor, torch.Tensor]] = []

    def catch(module, _inputs, output):
        bias = effective_bias(module)
        if bias is None or not output.requires_grad:  # no bias, or no gradient path (a frozen part under no_grad)
            return None
        caught.append((output, bias.detach()))
        return output.clone()

    handles = [m.register_forward_hook(catch) for m in model.modules() if isinstance(m, BIAS_LAYERS)]
    try:
        x = x.detach().requires_grad_(True)
        with torch.enable_grad():
            total = model(x).sum()
            grads = torch.autograd.grad(total, [x] + [out for out, _ in caught])
    finally:
        for h in handles:
            h.remove()
        model.train(was_training)
    bias_terms = []
    for g, (_, b) in zip(grads[1:], caught):
        shape = [1] * g.dim()
        shape[1] = len(b)
        bias_terms.append(g * b.view(shape))
    return total.detach(), (grads[0] * x).detach(), [t.detach() for t in bias_terms]


def _rescale(t: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """|t| min-max rescaled to [0, 1] over each sample's channels and pixels (RoboSaGA's _postProcess)."""
    t = t.abs()
    flat = t.reshape(len(t), -1)
    lo = flat.min(1).values.view(-1, *[1] * (t.dim() - 1))
    t = t - lo
    hi = t.reshape(len(t), -1).max(1).values.view(-1, *[1] * (t.dim() - 1))
    return t / (hi + eps)


def fullgrad_map(model: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """FullGrad saliency (B, C, H, W) -> (B, 1, H, W), unnormalized (the input term plus the conv layers' terms)."""
    _, input_term, bias_terms = full_gradients(model, x)
    h, w = x.shape[-2:]
    cam = _rescale(input_term).sum(1, keepdim=True)
    for term in bias_terms:
        if term.dim() == 4:  # convolutional layers (and BatchNorm2d) only, as RoboSaGA
            cam = cam + F.interpolate(_rescale(term).sum(1, keepdim=True), size=(h, w), mode="bilinear",
                                      align_corners=True)
    return cam


def normalize_maps(maps: torch.Tensor, cap: float = 1.0) -> torch.Tensor:
    """(B, 1, H, W) -> min-max rescaled to [0, 1] per image, then clipped at `cap` (RoboSaGA: 0.8)."""
    lo = maps.amin(dim=(1, 2, 3), keepdim=True)
    hi = maps.amax(dim=(1, 2, 3), keepdim=True)
    return ((maps - lo) / (hi - lo + 1e-6)).clamp(0, 1).clamp(max=cap)


def saliency_mix(frames: torch.Tensor, maps: torch.Tensor, backgrounds: torch.Tensor) -> torch.Tensor:
    """RoboSaGA's superimposition: frames * M + backgrounds * (1 - M); (N, C, H, W), maps (N, 1, H, W)."""
    return frames * maps + backgrounds * (1 - maps)


# ----------------------------------------------------------------------------------------------
# RoboSaGA's out-of-domain backgrounds, made procedurally: RoboSaGA loads a folder of photographs;
# here each background is a texture of this world's kinds with a second texture over it through a
# smooth random mask, drawn from a random stream of its own (tag BACKGROUND_STREAM), so that no
# background is any scene's floor, wall or obstacle (procedural scenes draw from [seed, 7919]).
# ----------------------------------------------------------------------------------------------
BACKGROUND_STREAM = 104_729


def background_image(index: int, size: int = 128) -> np.ndarray:
    """Background `index` (0, 1, ...): (size, size, 3) uint8 RGB."""
    rng = np.random.default_rng([index, BACKGROUND_STREAM])

    def texture() -> np.ndarray:
        return Texture(str(rng.choice(TEXTURE_KINDS)), tuple(int(c) for c in rng.integers(0, 256, 3)),
                       tuple(int(c) for c in rng.integers(0, 256, 3)), repeats=int(rng.integers(2, 13)),
                       seed=int(rng.integers(1 << 31))).image(size).astype(np.float32)

    base, over = texture(), texture()
    mask = cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), size / 8)
    mask = ((mask - mask.min()) / (np.ptp(mask) + 1e-9) > rng.uniform(0.3, 0.7)).astype(np.float32)
    mask = cv2.GaussianBlur(mask, (0, 0), 2.0)[..., None]
    return np.clip(base * (1 - mask) + over * mask, 0, 255).astype(np.uint8)


def background_pool(count: int, height: int, width: int) -> torch.Tensor:
    """`count` backgrounds resized to the frames' size -> (count, 3, H, W) float in [0, 1]."""
    if count < 1:
        raise ValueError(f"RoboSaGA needs at least 1 background, got {count}")
    images = [cv2.resize(background_image(i), (width, height), interpolation=cv2.INTER_AREA) for i in range(count)]
    return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float() / 255.0


def random_backgrounds(pool: torch.Tensor, count: int, generator: torch.Generator) -> torch.Tensor:
    """`count` backgrounds drawn from the pool (N, 3, H, W) in [0, 1], each rotated by a random angle in
    [0, 360) degrees (border pixels repeated) and shifted in brightness by U(-0.1, 0.1): RoboSaGA's transform."""
    picks = torch.randint(len(pool), (count,), generator=generator)
    angles = torch.rand(count, generator=generator) * 2 * math.pi
    shift = torch.rand(count, generator=generator) * 0.2 - 0.1
    bg = pool[picks]
    h, w = bg.shape[-2:]
    cos, sin = torch.cos(angles), torch.sin(angles)
    aspect = h / w  # rotate in pixel units on a non-square image
    theta = torch.stack([torch.stack([cos, -sin * aspect, torch.zeros(count)], 1),
                         torch.stack([sin / aspect, cos, torch.zeros(count)], 1)], 1)  # (count, 2, 3)
    grid = F.affine_grid(theta, list(bg.shape), align_corners=False)
    rotated = F.grid_sample(bg, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return (rotated + shift.view(-1, 1, 1, 1)).clamp(0, 1)


def saliency_augment(encoder, frames: torch.Tensor, pool: torch.Tensor, share: float, cap: float,
                     generator: torch.Generator) -> torch.Tensor:
    """RoboSaGA on a batch of windows (B, T, 3, H, W) (ImageNet-normalized): the first `share` of its B*T
    frames (the batch is in random order) become frame * M + background * (1 - M), M the encoder's FullGrad
    map (eval mode) rescaled per frame and capped at `cap`, the background normalized as the frames are."""
    b, t = frames.shape[:2]
    flat = frames.reshape(b * t, *frames.shape[2:])  # (B*T, 3, H, W)
    n = int(len(flat) * share)
    if n == 0:
        return frames
    maps = normalize_maps(fullgrad_map(encoder, flat[:n]), cap)  # (n, 1, H, W)
    mean, std = IMAGENET_MEAN.view(1, 3, 1, 1).to(flat.device), IMAGENET_STD.view(1, 3, 1, 1).to(flat.device)
    backgrounds = (random_backgrounds(pool, n, generator).to(flat.device) - mean) / std
    mixed = torch.cat([saliency_mix(flat[:n], maps, backgrounds), flat[n:]])
    return mixed.reshape(frames.shape)


# ----------------------------------------------------------------------------------------------
# ViSaRL (Liang et al. 2024): saliency as an input. A predictor trained on a few annotated frames
# maps each RGB frame to a saliency map, fed to the encoder as a fourth channel (its CNN path); the
# predictor is frozen while the policy trains and runs with it on the robot.
# ----------------------------------------------------------------------------------------------
class SaliencyPredictor(nn.Module):
    """A small encoder-decoder (ViSaRL uses PiCANet, a VGG-16 U-Net, at 224 x 224; this one is sized for
    64 x 32 frames): ImageNet-normalized RGB (N, 3, H, W) -> saliency (N, 1, H, W) in (0, 1)."""

    def __init__(self, width: int = 16):
        super().__init__()
        self.down1 = nn.Sequential(nn.Conv2d(3, width, 3, stride=2, padding=1), nn.BatchNorm2d(width), nn.ReLU())
        self.down2 = nn.Sequential(nn.Conv2d(width, 2 * width, 3, stride=2, padding=1), nn.BatchNorm2d(2 * width),
                                   nn.ReLU())
        self.up1 = nn.Sequential(nn.Conv2d(3 * width, width, 3, padding=1), nn.BatchNorm2d(width), nn.ReLU())
        self.out = nn.Conv2d(width + 3, 1, 3, padding=1)

    def forward(self, x):
        d1 = self.down1(x)  # (N, w, H/2, W/2)
        d2 = self.down2(d1)  # (N, 2w, H/4, W/4)
        u1 = self.up1(torch.cat([F.interpolate(d2, size=d1.shape[-2:], mode="bilinear", align_corners=False), d1], 1))
        u0 = F.interpolate(u1, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return torch.sigmoid(self.out(torch.cat([u0, x], 1)))  # (N, 1, H, W)


def visarl_loss(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """ViSaRL's saliency loss: ((1 / (1.05 - t)) * (p - t)^2).mean(), heavier where the target is salient."""
    return ((1.0 / (1.05 - target)) * (predicted - target) ** 2).mean()


class WithSaliency(nn.Module):
    """ViSaRL's encoder input: the frame and the frozen predictor's map as a fourth channel,
    (N, 3, H, W) -> encoder(cat(frame, saliency)) (N, D); the predictor stays in eval mode. A frame
    that comes with its map already, (N, 4, H, W) (train_student.py computes every stored frame's map
    once: the predictor is frozen), goes to the encoder as it is."""

    def __init__(self, encoder: nn.Module):
        super().__init__()
        self.predictor, self.encoder, self.out_dim = SaliencyPredictor().eval(), encoder, encoder.out_dim

    def forward(self, x):
        if x.shape[1] == 4:  # (N, 4, H, W): the frame and its map
            return self.encoder(x)
        with torch.no_grad():
            saliency = self.predictor(x)
        return self.encoder(torch.cat([x, saliency], 1))

    def train(self, mode: bool = True):
        super().train(mode)
        self.predictor.eval()
        return self
