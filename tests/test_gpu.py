"""The GPU path on a GPU (`make test-gpu`), which tests/test_gpu_path.py and the paper-shape tests can only
prove on the CPU: the training stages on CUDA in each precision, a GPU-trained checkpoint on the CPU, and
the exported files through ONNX Runtime's CUDA and TensorRT providers, each against a reference computed
on the CPU. Every test is skipped where torch sees no CUDA device (this project's machine and CI: 2 cores,
no GPU), so none of them has run in CI; run them on the GPU before trusting a GPU reproduction:

    make test-gpu     # pytest -m "gpu or paper_shape": these, then the paper shapes (device auto = CUDA there)

The provider tests need onnxruntime-gpu in place of requirements.txt's CPU wheel (and TensorRT for its
provider); without it they are skipped with that reason."""
import json
import shutil

import numpy as np
import pytest
import torch

import export_onnx
import train_teacher
from common.dataset import EpisodeDataset
from common.latency import gpu_providers
from common.onnx_policy import ort_session
from common.student import dataset_windows, load_student
from common.teacher import load_teacher
from stages import stage_ok

pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (torch.cuda.is_available())")]
GPU_PATH = ["--device", "cuda", "--loader-workers", "2", "--channels-last"]
MAX_DEPTH = 6.0


@pytest.fixture(scope="module")
def cuda_runs(smoke_recording, tmp_path_factory):
    """Per precision, a run directory with a teacher and a distilled student trained on CUDA (fp32 also
    exported), and beside them the same teacher trained on the CPU (same seed, same batches)."""
    runs = {}
    for precision in ("fp32", "bf16", "fp16", "cpu"):
        run = tmp_path_factory.mktemp(f"cuda_{precision}") / "run"
        shutil.copytree(smoke_recording, run)
        flags = [] if precision == "cpu" else [*GPU_PATH, "--precision", precision]
        stage_ok("train_teacher.py", "--run-dir", run, *flags)
        if precision != "cpu":
            stage_ok("train_student.py", "--run-dir", run, *flags)
        if precision == "fp32":
            stage_ok("export_onnx.py", "--run-dir", run, "--policies", "rgb_single_infonce", "--latency-runs", "5")
        runs[precision] = run
    return runs


@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_both_trainers_run_on_cuda_in_each_precision(cuda_runs, precision):
    run = cuda_runs[precision]
    for metrics_file in ("teacher_metrics.json", "rgb_single_infonce_metrics.json"):
        metrics = json.loads((run / metrics_file).read_text())
        assert metrics["device"].startswith("cuda"), (metrics_file, metrics["device"])
        assert np.isfinite(metrics["ae_test"]) and metrics["ae_test"] < 1.0, (metrics_file, metrics["ae_test"])
    for config_file in ("config_train_teacher.json", "config_rgb_single_infonce.json"):
        config = json.loads((run / config_file).read_text())
        assert config["precision"] == precision and config["channels_last"] and config["loader_workers"] == 2


def test_a_cuda_fp32_teacher_learns_what_the_cpu_teacher_learns(cuda_runs):
    # Same seed and batches; only the device differs (cuDNN's TF32 and kernel choices): the action error
    # on the test split agrees to 10%, which a device bug that changes what is learned (inputs on the
    # wrong scale, steps lost) breaks.
    cuda = json.loads((cuda_runs["fp32"] / "teacher_metrics.json").read_text())["ae_test"]
    cpu = json.loads((cuda_runs["cpu"] / "teacher_metrics.json").read_text())["ae_test"]
    assert abs(cuda - cpu) <= 0.1 * cpu, (cuda, cpu)


def test_a_cuda_trained_checkpoint_gives_the_same_actions_on_the_cpu(cuda_runs):
    # Train on a GPU, deploy on a CPU: the checkpoint is device-free (loaded to the CPU, weights only).
    run, cudnn_tf32 = cuda_runs["fp32"], torch.backends.cudnn.allow_tf32
    data = EpisodeDataset(run / "data" / "test")
    torch.backends.cudnn.allow_tf32 = False  # full fp32 convolutions for the comparison
    try:
        student, _ = load_student(run / "rgb_single_infonce.pt")
        frames, goals = dataset_windows(data, np.arange(8), "rgb", "single", student.window, MAX_DEPTH)
        teacher = load_teacher(run / "teacher.pt")
        depth, teacher_goals, _ = next(iter(train_teacher.batches(data, np.arange(8), 8, MAX_DEPTH, teacher.goal_history)))
        with torch.no_grad():
            for model, inputs in ((student, (frames, goals)), (teacher, (depth, teacher_goals))):
                on_cpu = model(*inputs)[0]
                on_cuda = model.cuda()(*(x.cuda() for x in inputs))[0].cpu()
                torch.testing.assert_close(on_cuda, on_cpu, atol=1e-4, rtol=1e-4)
    finally:
        torch.backends.cudnn.allow_tf32 = cudnn_tf32


@pytest.mark.parametrize("provider, precision", [("CUDAExecutionProvider", "fp32"), ("CUDAExecutionProvider", "fp16"),
                                                 ("TensorrtExecutionProvider", "fp16")])
def test_the_exported_window_runs_on_the_gpu_providers_as_torch_does(cuda_runs, provider, precision):
    if provider not in gpu_providers():
        pytest.skip(f"onnxruntime has no {provider} here (pip install onnxruntime-gpu; TensorRT for its provider)")
    run = cuda_runs["fp32"]
    student, _ = load_student(run / "rgb_single_infonce.pt")
    frames, goals = dataset_windows(EpisodeDataset(run / "data" / "test"), np.arange(4), "rgb", "single",
                                    student.window, MAX_DEPTH)
    with torch.no_grad():
        reference = student(frames, goals)[0].numpy()  # torch on the CPU
    sfx = "" if precision == "fp32" else "_fp16"
    options = [(provider, {"trt_fp16_enable": True})] if provider == "TensorrtExecutionProvider" else [provider]
    session = ort_session(run / "export" / f"rgb_single_infonce_window{sfx}.onnx", 1, options)
    assert session.get_providers()[0] == provider, session.get_providers()  # not a silent fall-back to the CPU
    actions = export_onnx.run_all(session, [{"frames": frames[i:i + 1].numpy(), "goals": goals[i:i + 1].numpy()}
                                            for i in range(len(frames))])
    bound = export_onnx.Args.fp32_tolerance if precision == "fp32" else export_onnx.Args.fp16_tolerance
    bound = max(bound, 1e-3) if provider == "CUDAExecutionProvider" and precision == "fp32" else bound  # TF32 kernels
    assert np.abs(actions - reference).max() <= bound, (provider, precision, np.abs(actions - reference).max())
    latency = json.loads((run / "export" / "latency.json").read_text())["latency"]
    assert any(r["backend"] == f"onnxruntime {provider}" for r in latency), "export_onnx.py timed this provider"

