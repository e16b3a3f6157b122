"""Where a stage's time goes: a py-spy profile of it, summarised as the shares of the project's phases.

    pip install py-spy                                   # not a dependency of the project: a tool to profile it
    py-spy record --subprocesses --rate 20 --nonblocking --format raw -o teacher.txt -- \
        .venv/bin/python train_teacher.py --preset cpu --run-dir runs/cpu --seed 1
    python benchmarks/profile_summary.py teacher.txt [--top 15]

py-spy samples the Python stack of every process of the stage (the main process and its rollout workers;
idle threads are not sampled), so a share is the fraction of the stage's busy samples whose stack passes
through a function (inclusive): shares of nested phases overlap, and shares of processes running side by
side add up over wall time. Prints one JSON line: the sample count, the inclusive share of each phase
below that appears in the profile, and the `--top` functions by self share (time in the function itself).
"""
from __future__ import annotations

import collections
import json
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common.cli import OneLineParser, positive, user_error  # noqa: E402

# label -> the function (file:qualified name, as py-spy names it) whose inclusive share is the phase's
PHASES = {
    "training steps (teacher)": "train_teacher.py:train_steps",
    "training steps (student)": "train_student.py:train_steps",
    "backward passes": "torch/autograd/graph.py:_engine_run_backward",
    "optimizer steps": "torch/optim/adam.py:adam",
    "action error on a split": "action_error",  # train_teacher.py's and train_student.py's
    "recording rollouts": "collect_expert.py:rollout",
    "DAgger rollouts": "common/dagger.py:_job",
    "closed-loop validation": "common/dagger.py:_validation_job",
    "evaluation episodes": "common/rollouts.py:run_episode",
    "probe": "common/probe.py:probe_embeddings",
    "rendering": "common/world.py:World.render",
    "expert state (range scan, nearest obstacles)": "common/env.py:expert_state",
    "planner expert": "common/expert.py:PlannerExpert.act",
    "student forward in the loop": "common/student.py:StreamingWindow.act",
    "teacher forward in the loop": "common/teacher.py:TeacherStream.act",
    "episode resets (layouts, planner grid)": "common/env.py:NavEnv.reset",
    "writing episodes": "common/dataset.py:write_episode",
    "imports": "<frozen importlib._bootstrap>:_find_and_load",
}
FRAME = re.compile(r"(?P<function>.*) \((?P<file>.*?):\d+\)$")


def frame_name(frame: str) -> str:
    """py-spy's 'function (path:line)' -> 'path relative to the project or site-packages:function'."""
    match = FRAME.match(frame.strip())
    if not match:
        return frame.strip()
    path = match["file"].split("/site-packages/")[-1]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__))) + os.sep
    return f"{path[len(root):] if path.startswith(root) else path}:{match['function']}"


def summarise(lines, top: int) -> dict:
    """py-spy raw lines ('frame;frame;... count') -> {'samples', 'phases': {label: share}, 'self': {fn: share}}."""
    inclusive, own, total = collections.Counter(), collections.Counter(), 0
    for number, line in enumerate(lines, 1):
        stack, _, count = line.rstrip("\n").rpartition(" ")
        if not count.isdigit():  # (a sample whose stack py-spy could not read has an empty one)
            raise ValueError(f"line {number} is not py-spy's raw format ('frame;frame;... count'): {line[:80]!r}")
        frames = [frame_name(f) for f in stack.split(";") if FRAME.match(f.strip())]
        total += int(count)
        for name in set(frames):
            inclusive[name] += int(count)
        if frames:
            own[frames[-1]] += int(count)
    if not total:
        raise ValueError("no samples")

    def share(n: int) -> float:
        return round(n / total, 4)
    phases = {}
    for label, target in PHASES.items():
        hits = [n for name, n in inclusive.items() if name == target or (":" not in target and name.endswith(":" + target))]
        if hits:
            phases[label] = share(max(hits) if ":" in target else sum(hits))
    return {"samples": total, "phases": phases, "self": {name: share(n) for name, n in own.most_common(top)}}


def main() -> None:
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("profile", help="a py-spy record --format raw output file")
    parser.add_argument("--top", type=positive(int), default=15, help="functions listed by self share")
    args = parser.parse_args()
    try:
        with open(args.profile, encoding="utf-8") as handle:
            summary = summarise(handle, args.top)
    except OSError as exc:
        user_error(f"profile {args.profile}: {exc.strerror or exc}")
    except (ValueError, UnicodeDecodeError) as exc:
        user_error(f"profile {args.profile}: {exc}")
    print(json.dumps({"profile": args.profile, **summary}))


if __name__ == "__main__":
    main()
