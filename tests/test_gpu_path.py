"""The GPU path of the training stages, where it runs on a CPU: loader worker processes give the
same batches as the single-process reader, bf16 autocast gives the fp32 step's loss to bf16's
precision, channels-last convolutions give the same outputs (and, as the cpu preset trains, the same step to
rounding), and the CLI flags run end to end
(tests/test_paired.py). CUDA itself, pinned memory and fp16 loss scaling need a GPU."""

import numpy as np
import pytest
import torch

import train_teacher
from common import student_data
from common.dataset import EpisodeDataset
from common.loader import autocast, batch_loader
from common.student import StudentPolicy
from common.teacher import TeacherPolicy

MAX_DEPTH = 6.0


@pytest.fixture(scope="module")
def train_split(recorded_run):
    return EpisodeDataset(recorded_run / "data" / "train")  # conftest's shared recording, copied


def test_teacher_loader_workers_give_the_single_process_batches(train_split):
    order = np.random.default_rng(3).permutation(len(train_split))
    alone = list(train_teacher.batches(train_split, order, 7, MAX_DEPTH, 3))
    pooled = list(train_teacher.batches(train_split, order, 7, MAX_DEPTH, 3, workers=2))
    assert len(alone) == len(pooled) == -(-len(order) // 7)
    for a, b in zip(alone, pooled):
        assert all(torch.equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("augment", [False, True])
def test_student_loader_workers_give_the_single_process_batches(train_split, augment):
    import functools
    tuples = student_data.load_tuples(train_split, "rgb", "single")
    batches = student_data.sample_batches(tuples["appearance"], 6, 30, False, np.random.default_rng(5))
    plans = [(idx, slot, [1, 0, k]) for k, (idx, slot) in enumerate(batches)]
    make = functools.partial(student_data.planned_batch, tuples, window=3, modality="rgb", max_depth=MAX_DEPTH,
                             augment=augment)
    alone, pooled = list(batch_loader(make, plans, 0)), list(batch_loader(make, plans, 2))
    assert len(alone) == len(pooled) == len(plans)
    for a, b in zip(alone, pooled):
        assert all((x is None and y is None) or torch.equal(x, y) for x, y in zip(a, b))
    if augment:  # the jitter is drawn from each plan's seed: the same with or without workers, not a no-op
        plain = student_data.make_batch(tuples, *plans[0][:1], 3, "rgb", MAX_DEPTH, slot=plans[0][1])
        assert not torch.equal(plain[0], alone[0][0])


def test_bf16_autocast_on_the_cpu_gives_the_fp32_outputs_to_bf16_precision():
    torch.manual_seed(0)
    teacher = TeacherPolicy("small_cnn", 32, 16, 32, goal_history=3).eval()
    student = StudentPolicy("rgb", "single", "small_cnn", 32, 16, 32, window=3).eval()
    depth, goals = torch.rand(4, 1, 16, 128), torch.randn(4, 3, 2)
    frames = torch.rand(4, 3, 3, 16, 32)
    cpu = torch.device("cpu")
    with torch.no_grad():
        for model, inputs in ((teacher, (depth, goals)), (student, (frames, goals))):
            reference = model(*inputs)[0]
            with autocast("bf16", cpu):
                low = model(*inputs)[0]
            assert low.dtype == torch.bfloat16  # autocast did run the layers in bf16
            torch.testing.assert_close(low.float(), reference, atol=3e-2, rtol=3e-2)  # bf16: 8 bits of mantissa


def test_channels_last_gives_the_same_outputs():
    torch.manual_seed(0)
    teacher = TeacherPolicy("small_cnn", 32, 16, 32, goal_history=3).eval()
    depth, goals = torch.rand(4, 1, 16, 128), torch.randn(4, 3, 2)
    with torch.no_grad():
        reference = teacher(depth, goals)[0]
        nhwc = teacher.to(memory_format=torch.channels_last)
        conv = next(m for m in nhwc.modules() if isinstance(m, torch.nn.Conv2d) and m.in_channels > 1)
        assert conv.weight.is_contiguous(memory_format=torch.channels_last) and not conv.weight.is_contiguous()
        out = nhwc(depth.contiguous(memory_format=torch.channels_last), goals)[0]
    torch.testing.assert_close(out, reference, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("network", ["teacher", "student"])
def test_the_cpu_presets_nhwc_training_step_is_the_nchw_step_to_rounding(network):
    """The cpu (and smoke) presets train in channels_last (issue 46: faster on a CPU too). One training-mode
    step from the same weights on the same batch, converted as the stages convert model and input: the same
    actions to 1e-5 and the same gradients to 1e-3 of the largest (the layout reorders the sums; batch norm's
    backward subtracts large terms), against torch's default NCHW step."""
    import train_student
    from common.loader import to_device
    assert train_teacher.PRESETS["cpu"]["channels_last"] and train_student.PRESETS["cpu"]["channels_last"]
    assert train_teacher.PRESETS["smoke"]["channels_last"] and train_student.PRESETS["smoke"]["channels_last"]
    g = torch.Generator().manual_seed(4)
    if network == "teacher":
        make = lambda: TeacherPolicy("small_cnn", 64, 16, 32, goal_history=3)  # noqa: E731
        batch = (torch.rand(6, 1, 32, 256, generator=g), torch.randn(6, 3, 2, generator=g))
    else:
        make = lambda: StudentPolicy("rgb", "single", "small_cnn", z_dim=64, goal_dim=16, hidden=32, window=5)  # noqa: E731
        batch = (torch.rand(6, 5, 3, 32, 64, generator=g), torch.randn(6, 5, 2, generator=g))
    target = torch.rand(6, 3, generator=g) * 2 - 1
    results = []
    for channels_last in (False, True):
        torch.manual_seed(0)
        model = make().train()
        if channels_last:
            model = model.to(memory_format=torch.channels_last)
        inputs = to_device(batch, torch.device("cpu"), channels_last)
        action = model(*inputs)[0]
        torch.nn.functional.mse_loss(action, target).backward()
        results.append((action.detach(), {n: p.grad for n, p in model.named_parameters() if p.grad is not None}))
    (ref_action, ref_grads), (action, grads) = results
    if network == "teacher":  # the 4-D depth batch went in as NHWC, as the teacher's loader sends it
        conv = next(m for m in make().to(memory_format=torch.channels_last).modules() if isinstance(m, torch.nn.Conv2d))
        assert conv.weight.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(action, ref_action, atol=1e-5, rtol=1e-5)
    assert ref_grads.keys() == grads.keys()
    largest = max(float(v.abs().max()) for v in ref_grads.values())
    for name, grad in grads.items():
        torch.testing.assert_close(grad, ref_grads[name], atol=1e-3 * largest, rtol=0, msg=name)
