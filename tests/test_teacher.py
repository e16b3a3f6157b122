"""The encoders and the quad-split teacher, and train_teacher.py through its CLI."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.encoders import ENCODERS, make_encoder, resnet18, resnet50
from common.teacher import (TeacherPolicy, join_quads, load_teacher, preprocess_goal, preprocess_omni_depth,
                            split_quads)
from common.world import split_omni

ROOT = Path(__file__).resolve().parents[1]


def torchvision_resnet_keys(blocks, bottleneck):
    """torchvision's ResNet state_dict keys, written out from its published layout."""
    bn = ["weight", "bias", "running_mean", "running_var", "num_batches_tracked"]
    keys = ["conv1.weight"] + [f"bn1.{s}" for s in bn]
    convs = 3 if bottleneck else 2
    for layer, n in enumerate(blocks, start=1):
        for b in range(n):
            prefix = f"layer{layer}.{b}"
            for c in range(1, convs + 1):
                keys += [f"{prefix}.conv{c}.weight"] + [f"{prefix}.bn{c}.{s}" for s in bn]
            if b == 0 and (layer > 1 or bottleneck):
                keys += [f"{prefix}.downsample.0.weight"] + [f"{prefix}.downsample.1.{s}" for s in bn]
    return keys + ["fc.weight", "fc.bias"]


def test_resnets_match_torchvision_keys_and_parameter_counts():
    r18, r50 = resnet18(3, 1000), resnet50(3, 1000)
    assert list(r18.state_dict()) == torchvision_resnet_keys([2, 2, 2, 2], bottleneck=False)
    assert list(r50.state_dict()) == torchvision_resnet_keys([3, 4, 6, 3], bottleneck=True)
    assert sum(p.numel() for p in r18.parameters()) == 11_689_512  # torchvision's published 11.7M
    assert sum(p.numel() for p in r50.parameters()) == 25_557_032  # and 25.6M


@pytest.mark.parametrize("name", ENCODERS)
@pytest.mark.parametrize("channels", [1, 3])
def test_encoder_output_shapes(name, channels):
    encoder = make_encoder(name, channels).eval()
    out = encoder(torch.randn(3, channels, 48, 96))
    assert out.shape == (3, encoder.out_dim) and torch.isfinite(out).all()


def test_pretrained_rgb_weights_load_into_a_depth_encoder(tmp_path):
    torch.manual_seed(0)
    rgb = resnet18(3, 1000)
    torch.save(rgb.state_dict(), tmp_path / "resnet18.pth")
    depth = make_encoder("resnet18", 1, pretrained=tmp_path / "resnet18.pth")
    torch.testing.assert_close(depth.conv1.weight, rgb.conv1.weight.sum(1, keepdim=True))
    torch.testing.assert_close(depth.layer4[1].conv2.weight, rgb.layer4[1].conv2.weight)
    grey = torch.rand(2, 1, 64, 64)  # a grey image: the depth net answers as the RGB net does
    rgb.fc = torch.nn.Identity()
    torch.testing.assert_close(depth.eval()(grey), rgb.eval()(grey.expand(-1, 3, -1, -1)), atol=1e-4, rtol=1e-4)
    with pytest.raises(FileNotFoundError, match="nothing.pth"):
        make_encoder("resnet18", 1, pretrained=tmp_path / "nothing.pth")
    with pytest.raises(ValueError, match="'vit'"):
        make_encoder("vit", 1)


def test_quad_split_and_join_are_exact_and_follow_camera_order():
    omni = torch.randn(2, 1, 6, 40)
    quads = split_quads(omni)
    assert quads.shape == (8, 1, 6, 10)
    torch.testing.assert_close(join_quads(quads), omni, rtol=0, atol=0)
    views = split_omni(omni[1, 0].numpy())  # the world's numpy split, (4, 6, 10)
    for k in range(4):
        np.testing.assert_array_equal(quads[4 + k, 0].numpy(), views[k])


def test_preprocessing_scales_depth_and_goal():
    depth = np.array([[0.0, 3.0, 6.0, 9.0]], np.float32)
    np.testing.assert_allclose(preprocess_omni_depth(depth, 6.0).numpy(), [[[[0.0, 0.5, 1.0, 1.0]]]])
    np.testing.assert_allclose(preprocess_goal([2.0, -4.0]).numpy(), [[0.5, -1.0]])


def test_checkpoint_round_trip_reproduces_outputs_exactly(tmp_path):
    from train_teacher import Args, save_teacher
    torch.manual_seed(0)
    args = Args(z_dim=48, goal_dim=8, hidden=16)
    model = TeacherPolicy(args.encoder, args.z_dim, args.goal_dim, args.hidden)
    optimizer = torch.optim.Adam(model.parameters())
    model(torch.rand(4, 1, 16, 64), torch.randn(4, 2))  # a training-mode pass moves the BN statistics
    model.eval()
    save_teacher(tmp_path / "teacher.pt", model, optimizer, args, {"image_width": 16}, 0, {})
    loaded = load_teacher(tmp_path / "teacher.pt")
    depth, goal = torch.rand(3, 1, 16, 64), torch.randn(3, 2)
    with torch.no_grad():
        (a1, z1), (a2, z2) = model(depth, goal), loaded(depth, goal)
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    torch.testing.assert_close(z1, z2, rtol=0, atol=0)


def test_teacher_overfits_a_tiny_batch():
    torch.manual_seed(0)
    model = TeacherPolicy("small_cnn", z_dim=32, goal_dim=8, hidden=32)
    depth, goal, action = torch.rand(8, 1, 16, 64), torch.randn(8, 2), torch.rand(8, 3) * 1.6 - 0.8
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        loss = torch.nn.functional.mse_loss(model(depth, goal)[0], action)
        first = first if first is not None else loss.item()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert loss.item() < first / 10


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("teacher") / "run"
    out = subprocess.run([sys.executable, str(ROOT / "collect_expert.py"), "--preset", "smoke", "--expert", "planner",
                          "--phases", "record", "--run-dir", str(run)], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    return run


def train(run, *extra):
    return subprocess.run([sys.executable, str(ROOT / "train_teacher.py"), "--preset", "smoke", "--run-dir", str(run),
                           *extra], cwd=ROOT, capture_output=True, text=True)


def test_cli_trains_resumes_and_round_trips(run_dir):
    out = train(run_dir)
    assert out.returncode == 0, out.stderr[-2000:]
    metrics = json.loads((run_dir / "teacher_metrics.json").read_text())
    assert metrics["ae_train"] >= 0 and metrics["ae_test"] >= 0 and len(metrics["history"]) == 2
    teacher = load_teacher(run_dir / "teacher.pt")
    action, z = teacher(torch.rand(3, 1, 16, 128), torch.randn(3, 2))
    assert action.shape == (3, 3) and z.shape == (3, 64)
    out = train(run_dir, "--resume", "--epochs", "3")  # one more epoch after the two done
    assert out.returncode == 0, out.stderr[-2000:]
    history = json.loads((run_dir / "teacher_metrics.json").read_text())["history"]
    assert [row["epoch"] for row in history] == [0, 1, 2]


def test_bad_inputs_are_named(run_dir, tmp_path):
    out = train(tmp_path / "empty")
    assert out.returncode != 0 and "meta.json" in out.stderr
    assert train(run_dir).returncode == 0
    last = run_dir / "teacher_last.pt"
    ckpt = torch.load(last, weights_only=True)
    ckpt["dataset"]["image_width"] = 999
    torch.save(ckpt, last)
    before = (run_dir / "teacher.pt").read_bytes()
    out = train(run_dir, "--resume", "--epochs", "3")
    assert out.returncode != 0 and "image_width" in out.stderr and "999" in out.stderr
    assert (run_dir / "teacher.pt").read_bytes() == before  # nothing overwritten
    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="broken.pt"):
        load_teacher(tmp_path / "broken.pt")
