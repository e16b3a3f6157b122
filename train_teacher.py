"""Stage 2: train the omni-view depth teacher by imitating the expert's actions (paper III-C, Eq. 2).

    python train_teacher.py --run-dir runs/cpu --preset cpu

Reads:  runs/NAME/data/{train,test}/ (written by collect_expert.py).
Writes: runs/NAME/config_train_teacher.json, teacher.pt (self-describing: model_args, the full
        args, the dataset fields it depends on), teacher_last.pt (each epoch, for --resume),
        teacher_metrics.json (action error on the train and held-out test splits).
Next:   python train_student.py --run-dir runs/NAME

Action error (AE), the project's one definition: the mean squared error between the policy's and
the expert's normalized actions, averaged over the three components and all samples of a split.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from common.checkpoint import check_trained_on, load_checkpoint, save_checkpoint
from common.cli import args_table, parse_args
from common.dataset import EpisodeDataset
from common.distributed import barrier, finish, init, shard, unwrap, wrap
from common.io import atomic_write_json, provenance
from common.teacher import TeacherPolicy, preprocess_goal, preprocess_omni_depth


@dataclass
class Args:
    run_dir: str = "runs/cpu"
    """the run directory: reads data/, writes teacher.pt"""
    preset: str = "cpu"
    seed: int = 1
    """seeds the initial weights and the epochs' sample order"""
    encoder: str = "small_cnn"
    """small_cnn (fast on a CPU), resnet18 or resnet50 (the paper's)"""
    pretrained: str = ""
    """optional torchvision ResNet .pth file to start the encoder from (ImageNet, as the paper)"""
    z_dim: int = 1024
    """dimension of the teacher embedding z1 (the paper: 1024, matching the student's z2)"""
    goal_dim: int = 64
    """width of the goal MLP's embedding"""
    hidden: int = 256
    """width of the action MLP"""
    epochs: int = 5
    """passes over the training split"""
    batch_size: int = 64
    """samples per optimizer step (per process under torchrun; the paper: 64)"""
    lr_encoder: float = 1e-3
    """encoder learning rate; the paper's 1e-5 is for ImageNet-initialized ResNets, a from-scratch
    small CNN needs a larger one"""
    lr_head: float = 1e-3
    """learning rate of the goal MLP, projection and action MLP (the paper: 1e-4)"""
    max_train_samples: int = 0
    """use at most this many training tuples (0: all)"""
    torch_threads: int = 2
    """torch intra-op threads"""
    device: str = "cpu"
    """cpu, cuda, cuda:N or auto (CUDA when present); under torchrun, DistributedDataParallel (common/distributed.py)"""
    resume: bool = False
    """continue from teacher_last.pt"""


PRESETS = {
    "smoke": dict(epochs=2, batch_size=8, z_dim=64, goal_dim=16, hidden=32, max_train_samples=48),
    "cpu": dict(z_dim=256, epochs=3),  # matches the cpu student, whose LSTM at z = 1024 costs more than its encoder; paper: 1024
    "paper": dict(encoder="resnet18", epochs=20, batch_size=64, lr_encoder=1e-5, lr_head=1e-4, device="auto"),
}
DATASET_FIELDS = ("schema_version", "image_width", "image_height", "num_cameras", "camera", "depth_units")


def batches(data: EpisodeDataset, indices: np.ndarray, batch_size: int, max_depth: float, device="cpu"):
    """Yield (omni depth (B, 1, H, 4W), goal (B, 2), expert action (B, 3)) tensors."""
    for start in range(0, len(indices), batch_size):
        idx = indices[start:start + batch_size]
        depth = np.stack([data.omni_depth(i) for i in idx])  # (B, H, 4W) metres
        yield (preprocess_omni_depth(depth, max_depth).to(device), preprocess_goal(data.goal_local[idx]).to(device),
               torch.from_numpy(data.action[idx]).to(device))


@torch.no_grad()
def action_error(model, data: EpisodeDataset, batch_size: int, max_depth: float) -> float:
    """The project's AE: mean squared error of normalized actions over a whole split."""
    model.eval()
    total, count = 0.0, 0
    device = next(model.parameters()).device
    for depth, goal, action in batches(data, np.arange(len(data)), batch_size, max_depth, device):
        total += F.mse_loss(model(depth, goal)[0], action, reduction="sum").item()
        count += action.numel()
    model.train()
    return total / count


def save_teacher(path: Path, model, optimizer, args: Args, dataset_fields: dict, epoch: int, metrics: dict):
    state = {k: v.cpu() for k, v in unwrap(model).state_dict().items()}
    save_checkpoint(path, {
        "model": state, "optimizer": optimizer.state_dict(),
        "model_args": {"encoder": args.encoder, "z_dim": args.z_dim, "goal_dim": args.goal_dim, "hidden": args.hidden},
        "args": dataclasses.asdict(args), "dataset": dataset_fields, "epoch": epoch, "metrics": metrics})


if __name__ == "__main__":
    args = parse_args(Args, PRESETS, description=__doc__.split("\n")[0])
    run_dir = Path(args.run_dir)
    dist = init(args.device)
    torch.manual_seed(args.seed)  # the same initial weights in every process
    torch.set_num_threads(args.torch_threads)
    train, test = EpisodeDataset(run_dir / "data" / "train"), EpisodeDataset(run_dir / "data" / "test")
    dataset_fields = {k: train.meta[k] for k in DATASET_FIELDS}
    max_depth = train.meta["camera"]["max_depth_m"]
    if dist.is_main:
        (run_dir / "config_train_teacher.json").unlink(missing_ok=True)  # describes finished outputs only: rewritten on success
        print(args_table(args))

    model = TeacherPolicy(args.encoder, args.z_dim, args.goal_dim, args.hidden, args.pretrained or None)
    # Two learning rates (paper IV-A): one for the encoder, one for everything after it.
    head = [p for n, p in model.named_parameters() if not n.startswith("encoder.")]
    optimizer = torch.optim.Adam([{"params": model.encoder.parameters(), "lr": args.lr_encoder},
                                  {"params": head, "lr": args.lr_head}])
    start_epoch, history = 0, []
    last_path = run_dir / "teacher_last.pt"
    if args.resume:
        ckpt = load_checkpoint(last_path, "teacher", "train_teacher.py")
        check_trained_on(ckpt["dataset"], dataset_fields, DATASET_FIELDS, f"--resume: {last_path}",
                         str(run_dir / "data" / "train" / "meta.json"))
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start_epoch, history = ckpt["epoch"] + 1, ckpt["metrics"]["history"]
        print(f"[teacher] resumed from {last_path} after epoch {ckpt['epoch']}")
    model = wrap(model, dist)  # to the device; DistributedDataParallel under torchrun
    optimizer.load_state_dict(optimizer.state_dict())  # moves a resumed optimizer's state to the device

    n_train = min(len(train), args.max_train_samples) if args.max_train_samples else len(train)
    started = time.time()
    for epoch in range(start_epoch, args.epochs):
        order = shard(np.random.default_rng([args.seed, epoch]).permutation(len(train))[:n_train], dist)
        losses, t0 = [], time.time()
        bar = tqdm(batches(train, order, args.batch_size, max_depth, dist.device), total=-(-len(order) // args.batch_size),
                   desc=f"[teacher] epoch {epoch}", disable=not dist.is_main)
        for step, (depth, goal, action) in enumerate(bar):
            loss = F.mse_loss(model(depth, goal)[0], action)  # Eq. 2 on normalized actions
            if not torch.isfinite(loss):
                raise RuntimeError(f"[teacher] loss is {loss.item()} at epoch {epoch}, step {step}; "
                                   f"no checkpoint was written for this epoch (lower --lr-encoder/--lr-head)")
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
        if dist.is_main:
            row = {"epoch": epoch, "train_loss": float(np.mean(losses)),
                   "samples_per_s": len(order) * dist.world_size / (time.time() - t0),
                   "ae_test": action_error(unwrap(model), test, 256, max_depth)}
            history.append(row)
            print(f"[teacher] {row}")
            save_teacher(last_path, model, optimizer, args, dataset_fields, epoch, {"history": history})
        barrier(dist)

    if not dist.is_main:
        finish(dist)
        raise SystemExit(0)
    model = unwrap(model)
    metrics = {"ae_train": action_error(model, train, 256, max_depth), "ae_test": action_error(model, test, 256, max_depth),
               "train_tuples": len(train), "test_tuples": len(test), "epochs": args.epochs,
               "train_minutes_this_run": (time.time() - started) / 60, "history": history,
               "parameters": sum(p.numel() for p in model.parameters()), "world_size": dist.world_size,
               "device": str(dist.device)}
    save_teacher(run_dir / "teacher.pt", model, optimizer, args, dataset_fields, args.epochs - 1, metrics)
    atomic_write_json(run_dir / "teacher_metrics.json", {**metrics, "provenance": provenance()})
    atomic_write_json(run_dir / "config_train_teacher.json", dataclasses.asdict(args))  # last: the run succeeded
    print(f"[teacher] AE train {metrics['ae_train']:.4f}, AE test {metrics['ae_test']:.4f} -> {run_dir / 'teacher.pt'}")
    finish(dist)
