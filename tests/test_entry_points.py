"""Every entry point answers --help (exit 0, a usage line, every flag's default), whatever its help
strings hold: a bare '%' in a field's docstring once crashed argparse for collect_expert.py and
export_onnx.py. Bad inputs, entry point by entry point: test_bad_input.py."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from stages import run_stage

ROOT = Path(__file__).resolve().parents[1]
ENTRY_POINTS = [["collect_expert.py"], ["train_teacher.py"], ["train_student.py"], ["evaluate.py"], ["export_onnx.py"],
                ["reproduce.py"], ["study.py"], ["-m", "common.world"]] + [[f"benchmarks/{p.name}"] for p in
                                                             sorted((ROOT / "benchmarks").glob("bench_*.py"))]


@pytest.mark.parametrize("entry", ENTRY_POINTS, ids=lambda e: e[-1])
def test_help_exits_zero_with_a_usage_line(entry):
    out = subprocess.run([sys.executable, *entry, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-1500:]
    assert out.stdout.startswith("usage:") and "--help" in out.stdout
    flags = set(re.findall(r"^ {2}(--[a-z][a-z-]*)", out.stdout, re.M)) - {"--help"}
    assert flags and out.stdout.count("(default:") >= len(flags), out.stdout  # every flag shows its default


@pytest.mark.parametrize("stage", ["collect_expert", "train_teacher", "train_student", "evaluate", "export_onnx"])
def test_every_flag_of_a_stage_has_help_with_its_default(stage, capsys):
    import dataclasses
    import importlib
    from common.cli import field_docs, parse_args
    module = importlib.import_module(stage)
    fields = [f.name for f in dataclasses.fields(module.Args) if f.name != "preset"]
    assert set(fields) <= set(field_docs(module.Args)), sorted(set(fields) - set(field_docs(module.Args)))
    with pytest.raises(SystemExit) as exit_:  # the stage's own parser, in this process (the script's: the test above)
        parse_args(module.Args, module.PRESETS, ["--help"])
    out = capsys.readouterr().out
    assert exit_.value.code == 0 and out.startswith("usage:")
    for name in fields:
        assert "--" + name.replace("_", "-") in out, name
    assert out.count("(default:") >= len(fields) + 1  # every field and --preset


def one_error_line(out) -> str:
    lines = [line for line in out.stderr.splitlines() if not line.startswith("pybullet build time")]
    assert out.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), out.stderr[-1500:]
    return lines[0]


@pytest.mark.parametrize("stage", ["collect_expert", "train_teacher", "train_student", "evaluate", "export_onnx"])
def test_a_run_dir_that_is_a_file_or_holds_no_data_is_one_line(stage, tmp_path):
    (tmp_path / "file").write_text("not a run directory")
    out = run_stage(f"{stage}.py", "--run-dir", tmp_path / "file", timeout=120)
    assert "is a file, not a directory" in one_error_line(out)
    if stage != "collect_expert":  # a reader on an empty run directory names the missing file
        out = run_stage(f"{stage}.py", "--run-dir", tmp_path / "empty", timeout=120)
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


@pytest.mark.parametrize("script,argv", [("deploy/policy_node.py", ["--ros-args", "-p", "export_dir:=runs/none"]),
                                         ("deploy/sim_robot.py", ["--export-dir", "runs/none/export"])])
def test_a_deploy_entry_point_without_ros_is_one_line(script, argv, tmp_path):
    """Without ROS 2 (an rclpy that cannot be imported, first on the path), each deploy/ entry point says so in
    one line naming make ros, exit 2, no traceback (whether or not this machine has ROS installed)."""
    (tmp_path / "rclpy").mkdir()
    (tmp_path / "rclpy" / "__init__.py").write_text("raise ModuleNotFoundError(\"No module named 'rclpy'\", name='rclpy')\n")
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / script), *argv], cwd=root, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(tmp_path)}, timeout=120)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "rclpy is not installed" in out.stderr and "make ros" in out.stderr and "Traceback" not in out.stderr
