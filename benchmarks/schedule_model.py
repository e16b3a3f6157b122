"""How long `make reproduce` would take on more cores: the stage graph scheduled on the stages' own times.

    python benchmarks/schedule_model.py                                   # results/cpu.json's reproduction
    python benchmarks/schedule_model.py --cost runs/cpu/reproduce.json --cores 2 4 8 16 32

Plans the reproduction the cost file recorded (its command: preset, seeds, --compare, ...) with reproduce.py's
own planner (the same graph reproduce.py runs), then schedules it as common/runner.py does: --jobs = the cores
halved, each stage in the plan's order once the stages writing its inputs are done, each taking the wall time
it took in that reproduction (2 cores: every training stage's 2 torch threads, fixed on every machine; the
rollout stages' workers 2). The model is conservative for the rollout stages (recording, evaluations), which
would use more workers where cores are idle, and optimistic where stages side by side slow each other down
(memory bandwidth). Prints one JSON line: per core count the makespan in minutes, against the serial sum in
the same run, and the critical path (the longest chain of dependent stages), which no core count beats.
"""
from __future__ import annotations

import json
import shlex
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from common.cli import OneLineParser, positive, user_errors  # noqa: E402
from common.runner import StageRunner  # noqa: E402


def makespan(order: list[str], needs: dict, seconds: dict, jobs: int) -> float:
    """List scheduling: at each moment the first stages of `order` whose dependencies are done, up to `jobs`."""
    done_at, running, now, pending = {}, {}, 0.0, list(order)
    while pending or running:
        for label in list(pending):
            if len(running) < jobs and all(d in done_at and done_at[d] <= now for d in needs[label]):
                running[label] = now + seconds[label]
                pending.remove(label)
        now = min(running.values())
        for label in [k for k, end in running.items() if end <= now]:
            done_at[label] = running.pop(label)
    return max(done_at.values())


def critical_path(order: list[str], needs: dict, seconds: dict) -> float:
    finish = {}
    for label in order:  # the plan lists every stage after the stages it reads from
        finish[label] = seconds[label] + max((finish[d] for d in needs[label]), default=0.0)
    return max(finish.values())


def main() -> None:
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--cost", default=str(ROOT / "results" / "cpu.json"),
                        help="a reproduction's reproduce.json, or results/cpu.json (its summary)")
    parser.add_argument("--cores", type=positive(int), nargs="+", default=[2, 4, 8, 16], help="core counts to model")
    parser.add_argument("--plan", default=None,
                        help="reproduce.py's flags to plan, e.g. '--seeds 1 2 3' for make reproduce from a make compare "
                             "cost file (default: the cost file's own command); each stage's time is still the file's")
    opts = parser.parse_args()
    with user_errors():
        cost = json.loads(Path(opts.cost).read_text())
        if "stages" not in cost or "command" not in cost:
            raise ValueError(f"{opts.cost}: no 'stages' and 'command' (a reproduce.json or results/<preset>.json)")
    import reproduce
    argv = shlex.split(opts.plan) if opts.plan is not None else shlex.split(cost["command"])[2:]  # "python reproduce.py ..."
    seconds = {s["stage"]: s["wall_s"] for s in cost["stages"] if "wall_s" in s}
    with tempfile.TemporaryDirectory() as folder:
        plan_opts = reproduce.parse_args(argv + ["--run-dir", folder])
        runner = StageRunner(Path(folder), ["--preset", plan_opts.preset])
        reproduce.plan_reproduction(runner, plan_opts, Path(folder))
        order, needs = [s.label for s in runner.plan], runner.dependencies()
    missing = [label for label in order if label not in seconds]
    if missing:
        parser.error(f"--cost {opts.cost}: no wall time for {', '.join(missing)} (a reproduction that ran every stage)")
    serial = sum(seconds[label] for label in order)
    print(json.dumps({"benchmark": "schedule_model", "cost": opts.cost, "planned": " ".join(argv),
                      "stages": len(order), "serial_min": round(serial / 60, 1),
                      "critical_path_min": round(critical_path(order, needs, seconds) / 60, 1),
                      "makespan_min": {str(c): round(makespan(order, needs, seconds, max(1, c // 2)) / 60, 1)
                                       for c in opts.cores}}))


if __name__ == "__main__":
    main()
