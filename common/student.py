"""The student (paper Fig. 2, Section III-D), the baselines built from the same parts, and the
closed-loop runner that drives any of them as on a robot.

One network covers every row of the paper's Tables II and III: the input `modality` is RGB or
depth, the `view` is the front camera alone or all four cameras side by side (the omni layout
of the teacher), and every variant has the same goal MLP, LSTM and window length T:

    frames (B, T, C, H, V*W) --(B*T, C, H, V*W)--> split into V views (B*T*V, C, H, W)
      --shared encoder--> (B*T*V, D) --> (B, T, V*D) ++ goal MLP (B, T, G)
      --LSTM over T--> last output z2 (B, z_dim) --action MLP--> action (B, 3) in [-1, 1]

C = 3 (RGB) or 1 (depth), V = 1 (single) or 4 (omni). The encoder works frame by frame, so a
robot only needs one encoder pass per control step: `encode_frames` is the per-frame part,
`head` the LSTM and MLPs over the cached embeddings of the last T frames (see `WindowPolicy`
and the streaming export).

The paper's `memory` is the window: the LSTM starts afresh at every window of T frames. With memory
"episode" (not in the paper; rsl_rl's recurrent students) the LSTM's state carries over the whole
episode instead, one LSTM step per control step, and the student trains on sequences of L frames
with truncated backpropagation through time (`sequence`: every step's action and z2):

    frames (B, L, C, H, V*W), state (h, c) --> actions (B, L, 3), z2 (B, L, z_dim), the state after step L

Preprocessing, one copy used by training, evaluation, DAgger and export: RGB uint8 is scaled to
[0, 1] and normalized with the ImageNet mean and std (what ImageNet-initialized ResNets expect;
harmless for a from-scratch encoder); depth in metres is divided by the camera's max depth, as
for the teacher; goals in the robot frame are divided by 4 m (`preprocess_goal`).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from common.checkpoint import load_checkpoint
from common.dataset import DEPTH_SCALE, window_indices
from common.encoders import IMAGENET_MEAN, IMAGENET_STD, make_encoder
from common.saliency import WithSaliency
from common.policy_parts import action_mlp, goal_mlp, preprocess_goal, split_quads
from common.world import NUM_CAMERAS

MODALITIES = ("rgb", "depth")
VIEWS = ("single", "omni")
MEMORIES = ("window", "episode")  # the LSTM afresh at every T-frame window (the paper), or its state over the episode


def num_views(view: str) -> int:
    if view not in VIEWS:
        raise ValueError(f"view {view!r} is not one of {VIEWS}")
    return 1 if view == "single" else NUM_CAMERAS


def select_views(views: np.ndarray, modality: str, view: str) -> np.ndarray:
    """The cameras a student sees, camera order kept: rgb (..., 4, H, W, 3) -> (..., V, H, W, 3),
    depth (..., 4, H, W) -> (..., V, H, W); 'single' is camera 0, the front one."""
    if view == "omni":
        return views
    camera_axis = views.ndim - (4 if modality == "rgb" else 3)
    return np.take(views, [0], axis=camera_axis)


def preprocess_frames(frames, modality: str, max_depth: float) -> torch.Tensor:
    """rgb (B, T, V, H, W, 3) uint8, or depth (B, T, V, H, W) metres -> (B, T, C, H, V*W) float32.

    The V views are laid side by side in camera order, as `to_omni` does for one panorama."""
    x = torch.as_tensor(np.asarray(frames))
    if modality == "rgb":
        if x.dtype != torch.uint8 or x.dim() != 6 or x.shape[-1] != 3:
            raise ValueError(f"rgb frames must be uint8 (B, T, V, H, W, 3), got {x.dtype} {list(x.shape)}")
        x = (x.float() / 255.0 - IMAGENET_MEAN) / IMAGENET_STD  # (B, T, V, H, W, 3)
        x = x.permute(0, 1, 5, 3, 2, 4)  # (B, T, 3, H, V, W)
    elif modality == "depth":
        if x.dim() != 5:
            raise ValueError(f"depth frames must be (B, T, V, H, W) metres, got {list(x.shape)}")
        x = (x.float().clamp(0, max_depth) / max_depth)[:, :, None]  # (B, T, 1, V, H, W)
        x = x.permute(0, 1, 2, 4, 3, 5)  # (B, T, 1, H, V, W)
    else:
        raise ValueError(f"modality {modality!r} is not one of {MODALITIES}")
    b, t, c, h, v, w = x.shape
    return x.reshape(b, t, c, h, v * w).contiguous()  # (B, T, C, H, V*W)


def stored_to_input(frames: np.ndarray, modality: str, max_depth: float) -> torch.Tensor:
    """Frames as the dataset stores them (B, T, V, H, W[, 3]): RGB uint8, depth uint16 millimetres ->
    the encoder's input (B, T, C, H, V*W)."""
    if modality == "depth":
        frames = frames.astype(np.float32) / DEPTH_SCALE  # mm -> m
    return preprocess_frames(frames, modality, max_depth)


def augment_color(frames: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Photometric jitter of RGB windows (B, T, V, H, W, 3) uint8, one draw per window so the T
    frames stay consistent: brightness x[0.5, 1.5], contrast and saturation blends in [0.5, 1.5],
    per-channel gains x[0.8, 1.2] (the ranges of common ColorJitter settings, fixed a priori)."""
    b = len(frames)
    x = frames.astype(np.float32) / 255.0
    shape = (b, 1, 1, 1, 1, 1)
    x = x * rng.uniform(0.5, 1.5, shape)  # brightness
    mean = x.mean(axis=(1, 2, 3, 4, 5), keepdims=True)
    x = mean + (x - mean) * rng.uniform(0.5, 1.5, shape)  # contrast
    grey = x.mean(axis=-1, keepdims=True)
    x = grey + (x - grey) * rng.uniform(0.5, 1.5, shape)  # saturation
    x = x * rng.uniform(0.8, 1.2, (b, 1, 1, 1, 1, 3))  # colour balance
    return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)


@torch.no_grad()
def per_stored_frame(fn, device, tuples: dict, modality: str, max_depth: float, batch_size: int = 256) -> np.ndarray:
    """fn on every stored frame of `tuples` in every appearance slot, once, in batches of encoder inputs
    (b, C, H, V*W) on `device` -> (N, K, *fn's output per frame) float32."""
    frames = tuples["frames"]
    n, k = frames.shape[:2]
    flat = frames.reshape(n * k, 1, *frames.shape[2:])  # (N*K, T=1, V, H, W[, 3])
    out = [fn(stored_to_input(flat[i:i + batch_size], modality, max_depth)[:, 0].to(device)).float().cpu().numpy()
           for i in range(0, n * k, batch_size)]
    return np.concatenate(out).reshape(n, k, *out[0].shape[1:])


def frozen_features(model, tuples: dict, max_depth: float, trunk: bool = False) -> np.ndarray:
    """A frozen encoder's embedding of every frame of `tuples` in every appearance slot, computed once
    -> (N, K, V*D) float32: what the encoder gives each frame of a window (eval mode, fixed weights), so
    a training step runs the goal MLP, LSTM and heads only. trunk: the frozen trunk's maps under tuned
    stages instead (StudentPolicy.encode_trunk) -> (N, K, V, C', H', W'), so a step runs the tuned stages on."""
    return per_stored_frame(model.encode_trunk if trunk else model.encode_frames, next(model.parameters()).device,
                            tuples, model.modality, max_depth)


class StudentPolicy(nn.Module):
    def __init__(self, modality: str = "rgb", view: str = "single", encoder: str = "small_cnn", z_dim: int = 1024,
                 goal_dim: int = 64, hidden: int = 256, window: int = 5, pretrained: str | None = None,
                 saliency_input: bool = False, memory: str = "window"):
        super().__init__()
        if modality not in MODALITIES or memory not in MEMORIES:
            raise ValueError(f"modality {modality!r} / memory {memory!r}: not one of {MODALITIES} / {MEMORIES}")
        if memory == "episode" and window != 1:
            raise ValueError(f"a student whose LSTM state carries over the episode sees one frame a step: window 1, not {window}")
        self.modality, self.view, self.window, self.memory = modality, view, int(window), memory
        self.views = num_views(view)
        in_channels = (3 if modality == "rgb" else 1) + (1 if saliency_input else 0)
        self.encoder = make_encoder(encoder, in_channels=in_channels, pretrained=pretrained)
        if saliency_input:  # ViSaRL's student: a saliency predictor's map as a fourth channel (common/saliency.py)
            self.encoder = WithSaliency(self.encoder)
        self.goal_mlp = goal_mlp(goal_dim)
        self.lstm = nn.LSTM(self.views * self.encoder.out_dim + goal_dim, z_dim, batch_first=True)
        self.action_mlp = action_mlp(z_dim, hidden)

    def freeze_encoder(self) -> None:
        """Keep the encoder as it is now (its initialization, or --pretrained weights): no gradients,
        and its BatchNorm statistics fixed (eval mode even while the rest trains)."""
        for p in self.encoder.parameters():
            p.requires_grad_(False)
        self.encoder_frozen = True
        self.encoder.eval()

    def freeze_trunk(self, stages: int) -> None:
        """Fine-tune only EfficientNet-Lite0's last `stages` stages and its head: the trunk before them (the
        stem and the earlier stages) keeps its weights, gets no gradients and stays in eval mode, so its
        output per frame never changes and can be computed once (encode_trunk; forward takes it)."""
        if not hasattr(self.encoder, "stage_start"):
            raise ValueError(f"only efficientnet-lite0 has stages to tune, not {type(self.encoder).__name__}")
        self.trunk_end = self.encoder.stage_start(stages)
        for module in self.encoder.trunk_modules(self.trunk_end):
            module.requires_grad_(False)
            module.eval()

    def train(self, mode: bool = True):
        super().train(mode)
        if getattr(self, "encoder_frozen", False):
            self.encoder.eval()
        if getattr(self, "trunk_end", None) is not None:
            for module in self.encoder.trunk_modules(self.trunk_end):
                module.eval()
        return self

    def encode_trunk(self, frames: torch.Tensor) -> torch.Tensor:
        """(N, C, H, V*W) single frames -> the frozen trunk's maps (N, V, C', H', W') (after freeze_trunk)."""
        n = frames.shape[0]
        views = split_quads(frames) if self.views == NUM_CAMERAS else frames  # (N*V, C, H, W)
        maps = self.encoder.trunk(views, self.trunk_end)
        return maps.reshape(n, self.views, *maps.shape[1:])

    def cameras(self) -> tuple[int, ...]:
        """The cameras this student looks at (what the world must render for it)."""
        if self.encoder.out_dim == 0:
            return ()
        return (0,) if self.views == 1 else tuple(range(NUM_CAMERAS))

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """(N, C, H, V*W) single frames -> (N, V*D) embeddings, views in camera order."""
        n = frames.shape[0]
        views = split_quads(frames) if self.views == NUM_CAMERAS else frames  # (N*V, C, H, W)
        return self.encoder(views).reshape(n, -1)  # (N, V*D)

    def head(self, frame_embeddings: torch.Tensor, goals: torch.Tensor):
        """(B, T, V*D), (B, T, 2) preprocessed goals -> action (B, 3), z2 (B, z_dim)."""
        fused = torch.cat([frame_embeddings, self.goal_mlp(goals)], dim=-1)  # (B, T, V*D + G)
        outputs, _ = self.lstm(fused)  # (B, T, z_dim)
        z_student = outputs[:, -1]  # the last step's output is z2
        return self.action_mlp(z_student), z_student

    def sequence(self, frame_embeddings: torch.Tensor, goals: torch.Tensor, state=None):
        """Memory "episode": (B, L, V*D), (B, L, 2) preprocessed goals, the LSTM state before step 1 ((h, c), each
        (1, B, z_dim); None: an episode's start, zeros) -> actions (B, L, 3), z2 (B, L, z_dim) at every step, the
        state after step L. Outputs at step l depend on steps <= l only: padding at a sequence's end changes none."""
        fused = torch.cat([frame_embeddings, self.goal_mlp(goals)], dim=-1)  # (B, L, V*D + G)
        outputs, state = self.lstm(fused, state)  # (B, L, z_dim)
        return self.action_mlp(outputs), outputs, state

    def embed(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, T, C, H, V*W) frames -> (B, T, V*D) embeddings, each frame on its own. Frames of 3 dimensions
        are a frozen encoder's embeddings computed beforehand, (B, T, V*D): returned as they are; of 6, the
        frozen trunk's maps (B, T, V, C', H', W') (encode_trunk): only the tuned stages run."""
        if frames.dim() == 3:
            return frames
        b, t = frames.shape[:2]
        if frames.dim() == 6:
            v = frames.shape[2]
            return self.encoder.tail(frames.reshape(b * t * v, *frames.shape[3:]), self.trunk_end).reshape(b, t, -1)
        return self.encode_frames(frames.reshape(b * t, *frames.shape[2:])).reshape(b, t, -1)

    def forward(self, frames: torch.Tensor, goals: torch.Tensor, state=None):
        """(B, T, C, H, V*W) frames (or what embed takes instead), (B, T, 2) -> action (B, 3), z2 (B, z_dim);
        memory "episode": (B, L, ...), (B, L, 2), state -> what `sequence` returns."""
        if self.memory == "episode":
            return self.sequence(self.embed(frames), goals, state)
        return self.head(self.embed(frames), goals)


def load_student(path) -> tuple[StudentPolicy, dict]:
    """Rebuild a student from its self-describing checkpoint (weights only), in eval mode.
    Returns (model, checkpoint) so callers can check the dataset fields it was trained on."""
    ckpt = load_checkpoint(path, "student", "train_student.py")
    model = StudentPolicy(**ckpt["model_args"])  # checkpoints before the episode memory lack `memory`: a window
    model.load_state_dict(ckpt["model"])
    return model.eval(), ckpt


def dataset_windows(data, picks, modality: str, view: str, window: int, max_depth: float):
    """Preprocessed windows ending at tuples `picks` of an EpisodeDataset, as the student sees them:
    frames (N, T, C, H, V*W), goals (N, T, 2); windows never cross an episode's start."""
    windows = window_indices(data.tuple_episode_start, picks, window)  # (N, T)
    frames = []
    for w in windows:
        views = np.stack([data.views(int(k))[0 if modality == "rgb" else 1] for k in w])  # (T, 4, H, W[, 3])
        frames.append(preprocess_frames(select_views(views, modality, view)[None], modality, max_depth)[0])
    goals = preprocess_goal(data.goal_local[windows].reshape(-1, 2)).reshape(len(windows), window, 2)
    return torch.stack(frames), goals


def student_inputs(model: StudentPolicy, data, pick: int, max_depth: float):
    """What a student sees at tuple `pick` of an EpisodeDataset: its window, frames (1, T, C, H, V*W) and goals
    (1, T, 2); memory "episode": its episode from the first frame to `pick`, (1, P, ...) and (1, P, 2)."""
    if model.memory == "window":
        return dataset_windows(data, [pick], model.modality, model.view, model.window, max_depth)
    prefix = np.arange(int(data.tuple_episode_start[pick]), pick + 1)
    frames, goals = dataset_windows(data, prefix, model.modality, model.view, 1, max_depth)  # (P, 1, ...)
    return frames.transpose(0, 1), goals.transpose(0, 1)


@torch.no_grad()
def dataset_z2(model: StudentPolicy, data, picks, max_depth: float) -> torch.Tensor:
    """z2 (N, z_dim) of a student at tuples `picks` of an EpisodeDataset as it drives: over each tuple's window;
    memory "episode": with the state carried from the first frame of its episode (each episode run once)."""
    picks = np.asarray(picks)
    if model.memory == "window":
        return model(*dataset_windows(data, picks, model.modality, model.view, model.window, max_depth))[1]
    z, starts = torch.zeros(len(picks), model.lstm.hidden_size), data.tuple_episode_start[picks]
    for start in np.unique(starts):
        mine = np.flatnonzero(starts == start)
        z[mine] = model(*student_inputs(model, data, int(picks[mine].max()), max_depth))[1][0, picks[mine] - start]
    return z


class StreamingWindow:
    """Drives a student as on a robot: one encoder pass per control step on the newest frame, the
    embeddings of the last T - 1 steps and the goals of the last T cached, padded at the episode
    start by repeating the first step (as the dataset's windows are). In eval mode this equals
    running the whole window. Subclasses supply `encode` (1, C, H, V*W) -> (1, V*D), and either
    `head` (1, T, V*D), (1, T, 2) -> (1, 3) or a whole `step`, as float32 numpy arrays.

        policy.reset(); action = policy.act(rgb (4, H, W, 3) uint8, depth (4, H, W) m, goal_local (2,) m)
    """

    def __init__(self, modality: str, view: str, window: int, max_depth: float):
        self.modality, self.view, self.window, self.max_depth = modality, view, window, max_depth
        self.reset()

    def reset(self) -> None:
        self.embeddings, self.goals = [], []

    def step(self, frame: np.ndarray, cached: list, goals: np.ndarray):
        """One control step: the newest frame (1, C, H, V*W), the T - 1 cached embeddings [(1, V*D)] and the
        last T goals (1, T, 2) -> action (1, 3), the frame's embedding (1, V*D)."""
        embedding = self.encode(frame)
        return self.head(np.stack(cached + [embedding], 1), goals), embedding

    def inputs(self, rgb: np.ndarray, depth: np.ndarray, goal_local) -> tuple[np.ndarray, np.ndarray]:
        """One observation -> the newest frame (1, C, H, V*W) and goal (1, 2), preprocessed."""
        views = select_views(rgb if self.modality == "rgb" else depth, self.modality, self.view)  # (V, H, W[, 3])
        frame = preprocess_frames(views[None, None], self.modality, self.max_depth)[:, 0].numpy()  # (1, C, H, V*W)
        return frame, preprocess_goal(goal_local).numpy()

    def act(self, rgb: np.ndarray, depth: np.ndarray, goal_local) -> np.ndarray:
        frame, goal = self.inputs(rgb, depth, goal_local)
        if not self.goals:  # the episode's first step pads the window with itself
            self.embeddings = [self.encode(frame)] * (self.window - 1) if self.window > 1 else []
            self.goals = [goal] * self.window
        self.goals = self.goals[1:] + [goal]
        action, embedding = self.step(frame, self.embeddings, np.stack(self.goals, 1))
        self.embeddings = (self.embeddings + [embedding])[1:]  # the last T - 1 ([] when T = 1)
        return action[0].astype(np.float32)


class WindowPolicy(StreamingWindow):
    """The torch student in its streaming form (see StreamingWindow); a student with memory "episode" keeps its
    LSTM state instead of a window (reset: zeros, the episode's start), one LSTM step a control step, which in eval
    mode equals `sequence` over the whole episode."""

    def __init__(self, model: StudentPolicy, max_depth: float):
        self.model = model.eval()
        super().__init__(model.modality, model.view, model.window, max_depth)

    def reset(self) -> None:
        super().reset()
        self.state = None  # (h, c), each (1, 1, z_dim), with memory "episode"

    @torch.no_grad()
    def act(self, rgb: np.ndarray, depth: np.ndarray, goal_local) -> np.ndarray:
        if self.model.memory == "window":
            return super().act(rgb, depth, goal_local)
        frame, goal = (torch.from_numpy(x) for x in self.inputs(rgb, depth, goal_local))
        action, _, self.state = self.model.sequence(self.model.encode_frames(frame)[:, None], goal[:, None], self.state)
        return action[0, 0].numpy().astype(np.float32)

    @torch.no_grad()
    def encode(self, frame: np.ndarray) -> np.ndarray:
        return self.model.encode_frames(torch.from_numpy(frame)).numpy()

    @torch.no_grad()
    def head(self, frame_embeddings: np.ndarray, goals: np.ndarray) -> np.ndarray:
        return self.model.head(torch.from_numpy(frame_embeddings), torch.from_numpy(goals))[0].numpy()


class WindowBatch:
    """Several episodes of one torch student in lock step (batched inference): per control step one encoder
    pass over the newest frame of every live episode and one head pass over their windows, each episode's
    window kept as StreamingWindow keeps it. The same arithmetic per episode as WindowPolicy.act, to float
    rounding (a batch of N sums in another blocking than a batch of 1; tests/test_student.py: 1e-6).

        batch = WindowBatch(policy, n); batch.reset(i); actions = batch.act(slots, rgbs, depths, goals)  # (len(slots), 3)
    """

    def __init__(self, policy: WindowPolicy, size: int):
        self.policy, self.size = policy, size
        self.started = np.zeros(size, bool)  # whether episode i has had its first step
        self.embeddings = None  # (size, T - 1, V*D) float32: each episode's last T - 1 embeddings, oldest first
        self.goals = np.zeros((size, policy.window, 2), np.float32)  # (size, T, 2): its last T goals
        self.state = None  # memory "episode": (2, 1, size, z_dim), each episode's (h, c)

    def reset(self, i: int) -> None:
        self.started[i] = False

    def act(self, slots: list[int], rgbs: list, depths: list, goals_local: list) -> np.ndarray:
        """Episodes `slots`' observations (rgb (4, H, W, 3) uint8, depth (4, H, W) m, goal (2,) m each) -> (N, 3)."""
        p, t, slots = self.policy, self.policy.window, np.asarray(slots)
        views = np.stack([select_views(rgb if p.modality == "rgb" else depth, p.modality, p.view)
                          for rgb, depth in zip(rgbs, depths)])  # (N, V, H, W[, 3])
        frames = preprocess_frames(views[:, None], p.modality, p.max_depth)[:, 0].numpy()  # (N, C, H, V*W)
        embeddings, goals = p.encode(frames), preprocess_goal(np.stack(goals_local)).numpy()  # (N, V*D), (N, 2)
        if p.model.memory == "episode":
            return self.state_step(slots, embeddings, goals)
        if self.embeddings is None:
            self.embeddings = np.zeros((self.size, t - 1, embeddings.shape[1]), np.float32)
        fresh = ~self.started[slots]  # an episode's first step pads its window with itself
        self.embeddings[slots[fresh]] = embeddings[fresh, None]
        self.goals[slots[fresh]] = goals[fresh, None]
        self.started[slots] = True
        self.goals[slots] = np.concatenate([self.goals[slots, 1:], goals[:, None]], 1)  # (N, T, 2)
        windows = np.concatenate([self.embeddings[slots], embeddings[:, None]], 1)  # (N, T, V*D)
        self.embeddings[slots] = windows[:, 1:]
        return p.head(windows, self.goals[slots]).astype(np.float32)

    @torch.no_grad()
    def state_step(self, slots: np.ndarray, embeddings: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Memory "episode": one LSTM step for episodes `slots` from their own states (zeros at an episode's start)."""
        if self.state is None:
            self.state = torch.zeros(2, 1, self.size, self.policy.model.lstm.hidden_size)
        index = torch.from_numpy(slots)
        self.state[:, :, index[torch.from_numpy(~self.started[slots])]] = 0.0
        self.started[slots] = True
        state = (self.state[0][:, index], self.state[1][:, index])  # (1, N, z_dim) each
        actions, _, (h, c) = self.policy.model.sequence(torch.from_numpy(embeddings)[:, None],
                                                        torch.from_numpy(goals)[:, None], state)
        self.state[0][:, index], self.state[1][:, index] = h, c
        return actions[:, 0].numpy().astype(np.float32)  # (N, 3)
