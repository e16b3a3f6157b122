"""Every entry point answers --help (exit 0, a usage line), whatever its help strings hold: a bare
'%' in a field's docstring once crashed argparse for collect_expert.py and export_onnx.py."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ENTRY_POINTS = [["collect_expert.py"], ["train_teacher.py"], ["train_student.py"], ["evaluate.py"], ["export_onnx.py"],
                ["reproduce.py"], ["-m", "common.world"]] + [[f"benchmarks/{p.name}"] for p in
                                                             sorted((ROOT / "benchmarks").glob("bench_*.py"))]


@pytest.mark.parametrize("entry", ENTRY_POINTS, ids=lambda e: e[-1])
def test_help_exits_zero_with_a_usage_line(entry):
    out = subprocess.run([sys.executable, *entry, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-1500:]
    assert out.stdout.startswith("usage:") and "--help" in out.stdout


@pytest.mark.parametrize("flags,needle", [(["--expert", "foo"], "--expert 'foo'"), (["--phases", "foo"], "--phases 'foo'"),
                                          (["--prefill", "foo"], "--prefill 'foo'"), (["--shard", "abc"], "--shard 'abc'"),
                                          (["--shard", "2/2"], "--shard '2/2'"), (["--image-width", "0"], "--image-width 0"),
                                          (["--train-tuples", "0"], "--train-tuples 0")])
def test_collect_expert_refuses_bad_flags_in_one_line_before_writing(tmp_path, flags, needle):
    run_dir = tmp_path / "run"
    out = subprocess.run([sys.executable, "collect_expert.py", "--preset", "smoke", "--run-dir", str(run_dir), *flags],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    lines = [line for line in out.stderr.splitlines() if not line.startswith("pybullet build time")]
    assert out.returncode == 2 and len(lines) == 1 and needle in lines[0] and lines[0].startswith("error: ")
    assert not run_dir.exists()  # nothing written


@pytest.mark.parametrize("stage", ["collect_expert", "train_teacher", "train_student", "evaluate", "export_onnx"])
def test_every_flag_of_a_stage_has_help_with_its_default(stage):
    import dataclasses
    import importlib
    from common.cli import field_docs
    module = importlib.import_module(stage)
    fields = [f.name for f in dataclasses.fields(module.Args) if f.name != "preset"]
    assert set(fields) <= set(field_docs(module.Args)), sorted(set(fields) - set(field_docs(module.Args)))
    out = subprocess.run([sys.executable, f"{stage}.py", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    for name in fields:
        assert "--" + name.replace("_", "-") in out.stdout, name
    assert out.stdout.count("(default:") >= len(fields) + 1  # every field and --preset


def one_error_line(out) -> str:
    lines = [line for line in out.stderr.splitlines() if not line.startswith("pybullet build time")]
    assert out.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), out.stderr[-1500:]
    return lines[0]


@pytest.mark.parametrize("stage", ["collect_expert", "train_teacher", "train_student", "evaluate", "export_onnx"])
def test_a_run_dir_that_is_a_file_or_holds_no_data_is_one_line(stage, tmp_path):
    (tmp_path / "file").write_text("not a run directory")
    out = subprocess.run([sys.executable, f"{stage}.py", "--preset", "smoke", "--run-dir", str(tmp_path / "file")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "is a file, not a directory" in one_error_line(out)
    if stage != "collect_expert":  # a reader on an empty run directory names the missing file
        out = subprocess.run([sys.executable, f"{stage}.py", "--preset", "smoke", "--run-dir", str(tmp_path / "empty")],
                             cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert "meta.json" in one_error_line(out)


def test_the_start_line_names_the_preset_and_only_the_changed_values():
    import train_teacher
    from common.cli import args_summary, parse_args
    args = parse_args(train_teacher.Args, train_teacher.PRESETS, ["--preset", "smoke", "--goal-history", "2"])
    line = args_summary(args, train_teacher.PRESETS, "train_teacher")
    assert "\n" not in line and line.startswith("[train_teacher] preset smoke, changed: --goal-history 2 (")
    assert "--epochs" not in line and "config_train_teacher.json" in line
    plain = parse_args(train_teacher.Args, train_teacher.PRESETS, ["--preset", "smoke"])
    assert "no flags changed" in args_summary(plain, train_teacher.PRESETS, "train_teacher")
