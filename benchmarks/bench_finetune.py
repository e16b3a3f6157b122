"""Benchmark an ImageNet-initialised student with its last stages tuned over cached trunk maps
(train_student.py --encoder efficientnet-lite0 --finetune-stages N) against the bare small-CNN student,
whole students as docs/experiments/default_choice.md trains them: what fixes lite0-tuned's N there.

    python benchmarks/bench_finetune.py --run-dir runs/cpu [--stages 3 2 1] [--validation-episodes 96]
        [--validation-appearances 24] [--layout nchw]

Prints one JSON line. In the same run, one after another on the same recording: the small-CNN student
(the baseline, the cpu preset's encoder) and a Lite0 student for each N, each the imitation-only twin
(--kd none: the encoder's cost is the same with distillation) with the comparison's closed-loop
validation, trained in a scratch directory beside the run's data (the run directory is not written).
Minutes per student (wall time of train_student.py, so the machine's other load counts: run it alone)
and each against the baseline; `largest_within_3x`: the largest N whose ratio is at most 3. The Ns are timed
from the largest down and the search stops at the first within 3x (no smaller N can be the largest); a Lite0
student still training at 3x the baseline's minutes is stopped there (it is not within 3x; reported under
stopped_past_3x_minutes), so the search takes at most 1 + 3 x len(--stages) baseline students' time. The
defaults are the comparison's students: its validation (96 episodes, 24 validation looks) and its layout
(NCHW, default_choice.py's LAYOUT).
"""
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from common.cli import OneLineParser, user_error  # noqa: E402
from common.io import atomic_write_json  # noqa: E402


def main() -> None:
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--run-dir", default="runs/cpu", help="a run directory with a recording (data/)")
    parser.add_argument("--stages", type=int, nargs="+", default=[3, 2, 1], help="the N of --finetune-stages to time")
    parser.add_argument("--validation-episodes", type=int, default=96,
                        help="each student's closed-loop validation episodes (default_choice.md's)")
    parser.add_argument("--validation-appearances", type=int, default=24,
                        help="each student's validation looks (default_choice.md's)")
    parser.add_argument("--layout", default="nchw", choices=["nchw", "nhwc"],
                        help="the students' training layout (nchw: --no-channels-last, default_choice.py's LAYOUT)")
    parser.add_argument("--seed", type=int, default=1, help="the students' training seed")
    parser.add_argument("--keep", default=None,
                        help="a directory to keep each timed student's checkpoint and metrics in (with its wall minutes "
                             "as bench_wall_minutes): default_choice.py reads a kept student as one it trained")
    opts = parser.parse_args()
    run_dir = Path(opts.run_dir).resolve()
    if not (run_dir / "data" / "train" / "meta.json").is_file():
        user_error(f"--run-dir {opts.run_dir}: {run_dir / 'data' / 'train' / 'meta.json'} missing (record first: "
                   f"python collect_expert.py --run-dir {opts.run_dir})")
    if not all(1 <= n <= 7 for n in opts.stages):
        user_error(f"--stages {opts.stages}: EfficientNet-Lite0 has stages 1 to 7")
    stages = sorted(set(opts.stages), reverse=True)
    variants = {"small_cnn": []} | {f"lite0-last{n}": ["--encoder", "efficientnet-lite0", "--finetune-stages", str(n),
                                                        "--lr-encoder", "1e-4"] for n in stages}
    common = ["--validation-episodes", str(opts.validation_episodes), "--validation-appearances",
              str(opts.validation_appearances), "--channels-last" if opts.layout == "nhwc" else "--no-channels-last"]
    minutes, stopped = {}, {}
    with tempfile.TemporaryDirectory() as scratch:
        for link in ("data", "expert.pt"):
            if (run_dir / link).exists():
                os.symlink(run_dir / link, Path(scratch) / link)
        for name, flags in variants.items():
            t0 = time.time()
            limit = None if name == "small_cnn" else 3.0 * 60 * minutes["small_cnn"]  # past 3x the answer is known
            student = subprocess.Popen([sys.executable, str(ROOT / "train_student.py"), "--preset", "cpu", "--run-dir",
                                        scratch, "--seed", str(opts.seed), "--kd", "none", "--name", name, *common,
                                        *flags], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                       start_new_session=True)  # its own process group: its rollout workers with it
            try:
                _, stderr = student.communicate(timeout=limit)
            except subprocess.TimeoutExpired:
                os.killpg(student.pid, signal.SIGKILL)
                student.communicate()
                stopped[name] = (time.time() - t0) / 60  # stopped at 3x the baseline: not within it
                continue
            if student.returncode:
                raise SystemExit(f"{name} failed:\n{stderr[-2000:]}")
            minutes[name] = (time.time() - t0) / 60
            if opts.keep:  # the student as train_student.py wrote it, and what it cost
                keep = Path(opts.keep)
                keep.mkdir(parents=True, exist_ok=True)
                shutil.copy2(Path(scratch) / f"{name}.pt", keep / f"{name}.pt")
                metrics = json.loads((Path(scratch) / f"{name}_metrics.json").read_text())
                atomic_write_json(keep / f"{name}_metrics.json", {**metrics, "bench_wall_minutes": minutes[name]})
            if name != "small_cnn" and minutes[name] <= 3.0 * minutes["small_cnn"]:
                break  # the largest N within 3x: the smaller ones cannot be the answer
    ratios = {name: m / minutes["small_cnn"] for name, m in minutes.items() if name != "small_cnn"}
    within = [n for n in stages if ratios.get(f"lite0-last{n}", float("inf")) <= 3.0]
    print(json.dumps({"benchmark": "finetune", "run_dir": str(run_dir), "validation_episodes": opts.validation_episodes,
                      "validation_appearances": opts.validation_appearances, "layout": opts.layout,
                      "student_minutes": minutes, "vs_small_cnn": ratios,
                      "stopped_past_3x_minutes": stopped,
                      "not_timed": [n for n in stages if f"lite0-last{n}" not in minutes | stopped],
                      "largest_within_3x": max(within) if within else None}))


if __name__ == "__main__":
    main()
