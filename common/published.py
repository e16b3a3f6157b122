"""The published alternatives to distillation (the paper's Table IV), each an RGB single-view student
without distillation trained with the same data, LSTM, heads, DAgger and budget as ours; train_student.py
reaches them through one seam, `PublishedMethod` (its --method flag: none, robosaga, visarl, cl4nav):

- RoboSaGA: saliency-guided augmentation of each batch (`common.saliency.saliency_augment`): a share of the
  frames become frame * M + background * (1 - M), M the encoder's FullGrad map.
- ViSaRL: a saliency predictor trained first on annotated frames (the clicks made from the simulator's
  geometry: `annotation_clicks`), then frozen; its map is the student's fourth input channel.
- CL4Nav: the encoder pretrained by NT-Xent between a frame's RGB and its depth, then frozen for the policy.

`args` is train_student.py's Args (read here, never imported: common/ does not climb back up to a stage).
"""
from __future__ import annotations

import time

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from common.cli import user_error
from common.dataset import DEPTH_SCALE, EpisodeDataset
from common.encoders import IMAGENET_MEAN, IMAGENET_STD
from common.env import to_robot_frame
from common.geometry import make_layout
from common.saliency import background_pool, saliency_augment, visarl_loss
from common.student import augment_color, per_stored_frame, preprocess_frames
from common.world import CameraModel

METHODS = ("none", "robosaga", "visarl", "cl4nav")
SALIENCY_CACHE_MAX_BYTES = 4 * 2**30  # ViSaRL's maps computed once (saliency_maps) up to this size


class PublishedMethod:
    """What a --method adds to train_student.py's loop, at four points; with --method none every hook is a
    no-op. check(args) before anything runs; prepare(model) after the model is built and before its
    optimizer (ViSaRL's predictor, CL4Nav's pretraining); cache(model, tuples) where the frames are held
    (ViSaRL's maps, once per stored frame); augment(model, frames, step) on each batch (RoboSaGA's mixing);
    `metrics` for the student's metrics file."""

    def __init__(self, args, train_data: EpisodeDataset, camera: dict, device):
        self.args, self.name, self.data, self.camera, self.device = args, args.method, train_data, camera, device
        self.saliency_input = self.name == "visarl"  # StudentPolicy's fourth input channel
        self.pool = (background_pool(args.saga_backgrounds, train_data.meta["image_height"], train_data.meta["image_width"])
                     if self.name == "robosaga" else None)
        self.augments_batches = self.pool is not None  # a batch's frames change from step to step
        self.metrics, self.cache_saliency = {}, None

    @staticmethod
    def check(args) -> None:
        """The one-line error for a --method and its flags that cannot run."""
        if args.method not in METHODS:
            user_error(f"--method {args.method!r} is not one of {METHODS}")
        if args.method != "none" and (args.kd != "none" or args.modality != "rgb" or args.view != "single"
                                      or args.encoder == "none"):
            user_error(f"--method {args.method} is an RGB single-view student without distillation (its own row of "
                       f"Table IV): it needs --kd none --modality rgb --view single and an encoder, got --kd {args.kd} "
                       f"--modality {args.modality} --view {args.view} --encoder {args.encoder}")
        if args.method == "robosaga" and not (0 < args.saga_share <= 1 and 0 < args.saga_cap <= 1
                                              and 0 <= args.saga_warmup < 1 and args.saga_backgrounds >= 1):
            user_error(f"--method robosaga needs --saga-share and --saga-cap in (0, 1], --saga-warmup in [0, 1) and "
                       f"--saga-backgrounds >= 1, got {args.saga_share}, {args.saga_cap}, {args.saga_warmup}, "
                       f"{args.saga_backgrounds}")
        if args.method == "visarl" and (args.visarl_frames < 1 or args.visarl_steps < 1 or args.encoder != "small_cnn"):
            user_error(f"--method visarl needs --visarl-frames >= 1, --visarl-steps >= 1 and --encoder small_cnn (its "
                       f"stem takes the fourth, saliency channel), got {args.visarl_frames}, {args.visarl_steps}, "
                       f"{args.encoder}")
        if args.method == "cl4nav" and (args.cl4nav_steps < 1 or args.cl4nav_batch < 2 or not args.cl4nav_tau > 0):
            user_error(f"--method cl4nav needs --cl4nav-steps >= 1, --cl4nav-batch >= 2 and --cl4nav-tau > 0, got "
                       f"{args.cl4nav_steps}, {args.cl4nav_batch}, {args.cl4nav_tau}")

    def prepare(self, model, train: dict, max_depth: float):
        """Before the student's optimizer: ViSaRL's predictor trained (not on --resume) and frozen; CL4Nav's
        encoder pretrained (not on --resume) and frozen. -> the model (on the CPU, as it came)."""
        if self.name == "visarl":
            if not self.args.resume:
                t0 = time.time()
                out = train_saliency_predictor(model.encoder.predictor, self.data, CameraModel(**self.camera), self.args,
                                               self.device)
                self.metrics["visarl_predictor"] = {**out, "seconds": time.time() - t0}
                print(f"[student] visarl saliency predictor: {self.metrics['visarl_predictor']}")
                model = model.cpu()
            model.encoder.predictor.requires_grad_(False)
        if self.name == "cl4nav":
            if not self.args.resume:
                t0 = time.time()
                front_depth = np.concatenate([np.asarray(e["depth_mm"])[:, 0] for e in self.data.episodes]).astype(
                    np.float32) / DEPTH_SCALE  # (N, H, W) metres, the front camera's
                out = cl4nav_pretrain(model.encoder.to(self.device), train["frames"][:, 0, 0], front_depth, max_depth,
                                      self.args, self.device)
                self.metrics["cl4nav_pretraining"] = {**out, "seconds": time.time() - t0}
                print(f"[student] cl4nav pretraining: {self.metrics['cl4nav_pretraining']}")
                model = model.cpu()
            model.freeze_encoder()
        return model

    def cache(self, model, tuples: dict, max_depth: float) -> None:
        """ViSaRL's frozen predictor on unjittered frames: every stored frame's map once (tuples['saliency']), not
        on every batch, where the maps (float32, 4/3 of the uint8 frames' bytes) fit in SALIENCY_CACHE_MAX_BYTES
        (decided on the first tuples given, the offline data)."""
        if self.name != "visarl" or self.args.augment != "none":
            return
        first = self.cache_saliency is None  # the offline data: decide, and say so
        if first:
            map_bytes = tuples["frames"].size * 4 // 3  # one float32 per pixel where the frames hold three uint8
            self.cache_saliency = map_bytes <= SALIENCY_CACHE_MAX_BYTES
            if not self.cache_saliency:
                print(f"[student] visarl: the maps would take {map_bytes / 2**30:.1f} GiB; the predictor runs on every "
                      f"batch instead")
        if self.cache_saliency:
            t0 = time.time()
            tuples["saliency"] = saliency_maps(model.encoder.predictor, tuples, max_depth)
            if first:
                print(f"[student] visarl: saliency maps of {len(tuples['action'])} tuples computed once in "
                      f"{time.time() - t0:.0f} s")

    def augment(self, model, frames: torch.Tensor, step: int, total_steps: int) -> torch.Tensor:
        """RoboSaGA's saliency-guided mixing of a batch after its warm-up (every other method: the frames as they are)."""
        if self.pool is None or step < self.args.saga_warmup * total_steps:
            return frames
        return saliency_augment(model.encoder, frames, self.pool, self.args.saga_share, self.args.saga_cap,
                                torch.Generator().manual_seed(self.args.seed * 1_000_003 + step))


def saliency_maps(predictor, tuples: dict, max_depth: float, batch_size: int = 256) -> np.ndarray:
    """ViSaRL's frozen predictor on every stored RGB frame of `tuples` in every appearance slot, once
    -> (N, K, 1, H, W) float32: the fourth channel make_batch appends, so that a training step does not
    run the predictor on every frame of every window (the same maps: eval mode, fixed weights)."""
    predictor.eval()  # as WithSaliency keeps it
    return per_stored_frame(predictor, next(predictor.parameters()).device, tuples, "rgb", max_depth, batch_size)


def annotation_clicks(data: EpisodeDataset, i: int, camera: CameraModel, nearest: int = 3) -> list[tuple]:
    """ViSaRL's human clicks on tuple i's front frame, made from the simulator's geometry: (u, v, what) at the
    `nearest` obstacles closest to the robot that are in view ('obstacle', half their height up), and at the
    goal when in view ('goal', on the floor); a point hidden behind something nearer (the recorded depth at its
    pixel is shorter) is not clicked."""
    episode, step = data.episodes[data.episode_of[i]], int(data.step_of[i])
    info, pose = episode["info"], data.pose[i]
    layout = make_layout(info["layout_seed"], info["density"], info["goal_mode"])
    depth = np.asarray(episode["depth_mm"][step, 0], np.float32) / DEPTH_SCALE  # (H, W) along the optical axis
    centres = np.concatenate([layout.cylinders[:, :2], layout.boxes[:, :2]])  # (M, 2) world
    extents = np.concatenate([layout.cylinders[:, 2], np.hypot(layout.boxes[:, 2], layout.boxes[:, 3])])
    heights = np.concatenate([layout.cylinders[:, 3], layout.boxes[:, 5]])
    local = to_robot_frame(pose, centres - pose[:2])  # (M, 2): forward, left

    def pixel(forward, left, up):
        u = camera.width / 2 - 0.5 - camera.focal_px * left / forward
        v = camera.height / 2 - 0.5 - camera.focal_px * up / forward
        return (u, v) if forward > 0.1 and 0 <= u < camera.width and 0 <= v < camera.height else None

    clicks = []
    for k in np.argsort(np.hypot(local[:, 0], local[:, 1])):
        near_face = local[k, 0] - extents[k]
        at = pixel(local[k, 0], local[k, 1], min(heights[k], camera.mount_height) / 2 - camera.mount_height)
        if at is not None and near_face > 0 and depth[int(at[1]), int(at[0])] >= near_face - 0.1:
            clicks.append((*at, "obstacle"))
        if len(clicks) == nearest:
            break
    goal = data.goal_local[i]
    at = pixel(goal[0], goal[1], -camera.mount_height)  # on the floor
    if at is not None and depth[int(at[1]), int(at[0])] >= goal[0] - 0.15:
        clicks.append((*at, "goal"))
    return clicks


def saliency_annotation(data: EpisodeDataset, i: int, camera: CameraModel, nearest: int = 3) -> np.ndarray:
    """The annotated map of tuple i: a Gaussian blob at each of its clicks (ViSaRL's form, full width at half
    maximum 1/16 of the image width: its 25 px of 400) -> (H, W) float32, maximum 1 (all zero: no clicks)."""
    clicks = annotation_clicks(data, i, camera, nearest)
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    fwhm = camera.width / 16
    heat = np.zeros((camera.height, camera.width), np.float32)
    for cu, cv, _ in clicks:
        heat += np.exp(-4 * np.log(2) * ((u - cu) ** 2 + (v - cv) ** 2) / fwhm ** 2).astype(np.float32)
    return heat / heat.max() if heat.max() > 0 else heat


def train_saliency_predictor(predictor, data: EpisodeDataset, camera: CameraModel, args, device) -> dict:
    """ViSaRL's predictor on `args.visarl_frames` annotated front frames (one from each of as many episodes,
    evenly spaced), colour-jittered (this project's --augment color ranges; ViSaRL: ColorJitter(0.4, 0.4, 0.4,
    0.2)), AdamW (weight decay 0.005, ViSaRL's), lr 1e-3, its loss; as many other annotated frames measure it."""
    rng = np.random.default_rng([args.seed, 31])
    episodes = np.linspace(0, len(data.episodes) - 1, min(2 * args.visarl_frames, len(data.episodes))).round().astype(int)
    picks = [int(data.starts[e] + rng.integers(data.episodes[e]["info"]["length"])) for e in episodes]
    held_out, picks = picks[1::2], picks[0::2]
    def frames_and_maps(idx):
        rgb = np.stack([data.views(i)[0][0] for i in idx])  # (N, H, W, 3) uint8
        maps = torch.from_numpy(np.stack([saliency_annotation(data, i, camera) for i in idx]))[:, None]
        return rgb, maps
    rgb, maps = frames_and_maps(picks)
    optimizer = torch.optim.AdamW(predictor.parameters(), lr=1e-3, weight_decay=0.005)
    predictor.to(device).train()
    losses = []
    for _ in tqdm(range(args.visarl_steps), desc="[student] visarl saliency predictor", disable=None):
        batch = rng.choice(len(picks), size=min(8, len(picks)), replace=False)
        jittered = augment_color(rgb[batch][:, None, None], rng)  # (b, 1, 1, H, W, 3)
        x = preprocess_frames(jittered, "rgb", camera.max_depth)[:, 0].to(device)  # (b, 3, H, W)
        loss = visarl_loss(predictor(x), maps[batch].to(device))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    predictor.eval()
    out = {"frames": len(picks), "steps": args.visarl_steps, "loss_first": losses[0],
           "loss_last_tenth": float(np.mean(losses[-max(len(losses) // 10, 1):])),
           "clicks_per_frame": float((maps.flatten(1).amax(1) > 0).float().mean())}
    if held_out:
        rgb_h, maps_h = frames_and_maps(held_out)
        with torch.no_grad():
            x = preprocess_frames(rgb_h[:, None, None], "rgb", camera.max_depth)[:, 0].to(device)
            out["loss_held_out_frames"] = float(visarl_loss(predictor(x), maps_h.to(device)))
            out["loss_held_out_frames_mean_map"] = float(visarl_loss(maps.mean(0, keepdim=True).expand_as(maps_h).to(device),
                                                                     maps_h.to(device)))  # a map-free reference
    return out


def nt_xent(a: torch.Tensor, b: torch.Tensor, tau: float) -> torch.Tensor:
    """CL4Nav's loss (SimCLR's NT-Xent): 2B embeddings, a_i and b_i a positive pair, every other of the
    2B - 2 a negative; cross-entropy over cosine similarity / tau with the sample itself left out."""
    z = F.normalize(torch.stack([a, b], dim=1).reshape(2 * len(a), -1), dim=1)  # (2B, D): a0, b0, a1, b1, ...
    logits = (z @ z.T / tau).fill_diagonal_(float("-inf"))
    partner = torch.arange(len(z), device=z.device) ^ 1  # 0 <-> 1, 2 <-> 3, ...
    return F.cross_entropy(logits, partner)


def paired_views(rgb: torch.Tensor, depth: torch.Tensor, generator: torch.Generator):
    """CL4Nav's paired augmentation of (B, 3, H, W) RGB and depth: the same random resized crop (area
    U(0.08, 1), aspect ratio in [3/4, 4/3]), horizontal flip (p 0.5) and Gaussian blur (sigma U(0.1, 2),
    kernel 0.1 x the width, odd) on both images of a pair."""
    n, _, h, w = rgb.shape
    area = torch.empty(n).uniform_(0.08, 1.0, generator=generator)
    ratio = torch.exp(torch.empty(n).uniform_(np.log(3 / 4), np.log(4 / 3), generator=generator))
    crop_w = torch.sqrt(area * ratio).clamp(max=1.0)  # fractions of the width and height
    crop_h = torch.sqrt(area / ratio).clamp(max=1.0)
    cx = (torch.rand(n, generator=generator) * (1 - crop_w) + crop_w / 2) * 2 - 1  # centres in [-1, 1]
    cy = (torch.rand(n, generator=generator) * (1 - crop_h) + crop_h / 2) * 2 - 1
    flip = torch.where(torch.rand(n, generator=generator) < 0.5, -1.0, 1.0)
    zero = torch.zeros(n)
    theta = torch.stack([torch.stack([crop_w * flip, zero, cx], 1), torch.stack([zero, crop_h, cy], 1)], 1)
    grid = F.affine_grid(theta.to(rgb.device), [n, 3, h, w], align_corners=False)
    both = F.grid_sample(torch.cat([rgb, depth], 1), grid, mode="bilinear", padding_mode="border", align_corners=False)
    size = int(0.1 * w) | 1
    sigma = torch.empty(n).uniform_(0.1, 2.0, generator=generator)
    x = torch.arange(size, dtype=torch.float32) - size // 2
    kernel = torch.exp(-x[None] ** 2 / (2 * sigma[:, None] ** 2))
    kernel = (kernel / kernel.sum(1, keepdim=True)).to(rgb.device)  # (n, size), one per pair
    c = both.shape[1]
    k_h = kernel.repeat_interleave(c, 0)[:, None, None, :]  # (n*c, 1, 1, size)
    flat = both.reshape(1, n * c, h, w)
    flat = F.conv2d(F.pad(flat, (size // 2, size // 2, 0, 0), mode="replicate"), k_h, groups=n * c)
    flat = F.conv2d(F.pad(flat, (0, 0, size // 2, size // 2), mode="replicate"), k_h.transpose(2, 3), groups=n * c)
    both = flat.reshape(n, c, h, w)
    return both[:, :3], both[:, 3:]


def cl4nav_pretrain(encoder, rgb: np.ndarray, depth_m: np.ndarray, max_depth: float, args, device) -> dict:
    """Stage one of CL4Nav: the shared encoder and a projection head (Linear-ReLU-Linear to 128, dropped
    afterwards) trained by NT-Xent between each front RGB frame (N, H, W, 3) uint8 and its depth (N, H, W)
    metres (made three channels and normalized as RGB is); Adam, lr 3e-4, weight decay 1e-4 (CL4Nav's)."""
    head = torch.nn.Sequential(torch.nn.Linear(encoder.out_dim, encoder.out_dim), torch.nn.ReLU(),
                               torch.nn.Linear(encoder.out_dim, 128)).to(device)
    optimizer = torch.optim.Adam(list(encoder.parameters()) + list(head.parameters()), lr=3e-4, weight_decay=1e-4)
    generator = torch.Generator().manual_seed(args.seed)
    rng = np.random.default_rng([args.seed, 77])
    mean, std = IMAGENET_MEAN.view(1, 3, 1, 1), IMAGENET_STD.view(1, 3, 1, 1)
    encoder.train()
    losses, top1 = [], []
    for _ in tqdm(range(args.cl4nav_steps), desc="[student] cl4nav pretraining", disable=None):
        idx = rng.choice(len(rgb), size=min(args.cl4nav_batch, len(rgb)), replace=False)
        x_rgb = torch.from_numpy(rgb[idx]).permute(0, 3, 1, 2).float() / 255.0  # (B, 3, H, W) in [0, 1]
        x_depth = (torch.from_numpy(depth_m[idx]).float().clamp(0, max_depth) / max_depth)[:, None].repeat(1, 3, 1, 1)
        x_rgb, x_depth = paired_views(x_rgb, x_depth, generator)
        a = head(encoder(((x_rgb - mean) / std).to(device)))
        b = head(encoder(((x_depth - mean) / std).to(device)))
        loss = nt_xent(a, b, args.cl4nav_tau)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
        with torch.no_grad():  # does each RGB frame find its own depth among the batch's depth frames?
            top1.append(float((F.normalize(a, dim=1) @ F.normalize(b, dim=1).T).argmax(1).eq(
                torch.arange(len(a), device=a.device)).float().mean()))
    tail = max(len(losses) // 10, 1)
    return {"steps": args.cl4nav_steps, "batch": args.cl4nav_batch, "tau": args.cl4nav_tau,
            "loss_first": losses[0], "loss_last_tenth": float(np.mean(losses[-tail:])),
            "rgb_to_depth_top1_last_tenth": float(np.mean(top1[-tail:]))}
