"""The runners' stage graph (reproduce.py, study.py): each stage a subprocess, started as soon as the
stages whose outputs it reads have finished, as many at once as --jobs allows.

A runner plans every stage first (StageRunner.stage, .evaluation, .command: its command, the files it reads
and writes, and how to tell it is done already), then run() starts each stage whose inputs are ready. A stage
depends on the stages whose outputs are among its inputs, nothing else, so the order of the plan only breaks
ties. Whether a stage is done already (its outputs newer than its inputs and its recorded config the one it
would run with now) is decided when it becomes ready, as the serial runner decided it when it came to it. A
failed stage stops the stages that read its outputs, and no other; run() then exits with one line naming it.

The weights and episodes do not depend on --jobs: every stage runs the same command with the same inputs
(its torch threads are its own flag, fixed, never the machine's), only when it starts differs.

Each stage's output goes to logs/<label>.log; with one job it is also echoed, as it comes. reproduce.json
(study_cost.json) keeps, per stage, its wall time, peak memory (GNU time), commit, start and end (seconds
from the invocation's start), torch threads and workers, and which stages ran beside it.

A runner holds its run directory (hold_run_dir): a second runner there, or a stage started by hand in it or
in a directory under it, is refused in one line naming the holder (common.cli.check_run_dir).
"""
from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from common.cli import RUNNER_ENV, available_cores, comparable, hold_run_dir, user_error
from common.io import provenance

ROOT = Path(__file__).resolve().parents[1]
POLL_S = 0.2  # how often the scheduler looks at its running stages


def recorded(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def config_of(args) -> dict:
    """A stage's parsed Args as the config it records, JSON-normalized, RESULT_NEUTRAL settings left out."""
    return comparable(json.loads(json.dumps(dataclasses.asdict(args))))


def expected_config(module, argv: list[str]) -> dict:
    """The config a stage would record for these flags (its Args after its presets)."""
    return config_of(module.parse_args(module.Args, module.PRESETS, argv))


def time_file_cost(path: Path) -> dict:
    """What GNU time wrote for one stage run (logs/<stage>.time): {'wall_s', 'peak_rss_mb'}, {} if absent.
    It is the stage's own record, so it outlives an invocation killed before it wrote its cost file."""
    text = path.read_text() if path.is_file() else ""
    cost = {}
    if match := re.search(r"Maximum resident set size \(kbytes\): (\d+)", text):
        cost["peak_rss_mb"] = round(int(match.group(1)) / 1024)
    if match := re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): ([\d:.]+)", text):
        seconds = 0.0
        for part in match.group(1).split(":"):
            seconds = 60 * seconds + float(part)
        cost["wall_s"] = round(seconds, 1)
    return cost


def timed(argv: list[str], time_file: Path) -> list[str]:
    """The stage's command (a script and its flags) under GNU time where the machine has it."""
    command = [sys.executable, *argv]
    return ["/usr/bin/time", "-v", "-o", str(time_file)] + command if Path("/usr/bin/time").is_file() else command


def stage_cost(run) -> dict:
    """A finished stage's cost (Running's or Submitted's): its wall time from its start, GNU time's peak memory,
    the commit it ran."""
    return {"stage": run.label, "skipped": False, "wall_s": round(time.time() - run.t0, 1),
            "peak_rss_mb": time_file_cost(run.time_file).get("peak_rss_mb"), "commit": run.commit}


class Running:
    """One stage's subprocess under GNU time (wall time, peak RSS), its output copied into logs/<label>.log (and
    to this terminal with echo) by a thread, as it comes."""

    def __init__(self, label: str, argv: list[str], log_dir: Path, tag: str, echo: bool):
        log_dir.mkdir(parents=True, exist_ok=True)
        self.label, self.log_path, self.time_file = label, log_dir / f"{label}.log", log_dir / f"{label}.time"
        print(f"\n[{tag}] {label}: {' '.join(argv)}", flush=True)
        self.commit = provenance()["commit"]  # the code the stage runs, read before it starts
        self.t0 = time.time()
        self.process = subprocess.Popen(timed(argv, self.time_file), cwd=ROOT, stdout=subprocess.PIPE,
                                        stderr=subprocess.STDOUT, text=True,
                                        env={**os.environ, RUNNER_ENV: str(os.getpid())})
        self.copier = threading.Thread(target=self._copy, args=(echo,), daemon=True)
        self.copier.start()

    def _copy(self, echo: bool) -> None:
        with open(self.log_path, "w") as log:
            for line in self.process.stdout:
                log.write(line)
                if echo:
                    sys.stdout.write(line)

    def poll(self) -> int | None:
        return self.process.poll()

    def cost(self) -> dict:
        self.copier.join()
        return stage_cost(self)


def run_logged(command: list[str], log_path: str, runner_pid: int) -> int:
    """A submitit job's body (on a SLURM node, or a local subprocess): the stage's command, its output into its
    log. -> its exit status. Importable by name, so that the job pickles no code of its own."""
    with open(log_path, "w") as log:
        return subprocess.run(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                              env={**os.environ, RUNNER_ENV: str(runner_pid)}).returncode


class Submitted:
    """One stage as one submitit job (SLURM, or submitit's local executor: the same code path without SLURM),
    submitted when the stages writing its inputs are done; its output in logs/<label>.log."""

    def __init__(self, label: str, argv: list[str], log_dir: Path, tag: str, executor):
        log_dir.mkdir(parents=True, exist_ok=True)
        self.label, self.log_path, self.time_file = label, log_dir / f"{label}.log", log_dir / f"{label}.time"
        self.commit, self.t0 = provenance()["commit"], time.time()
        executor.update_parameters(name=label)
        self.job = executor.submit(run_logged, timed(argv, self.time_file), str(self.log_path), os.getpid())
        print(f"[{tag}] {label}: submitted as job {self.job.job_id}: {' '.join(argv)}", flush=True)

    def poll(self) -> int | None:
        if not self.job.done():
            return None
        try:
            return self.job.result()
        except Exception as exc:  # submitit's UncompletedJobError: killed, out of time or memory, node lost
            with open(self.log_path, "a") as log:
                log.write(f"\n[runner] job {self.job.job_id} ended without a result: {exc}\n")
            return -1

    def cost(self) -> dict:
        return {**stage_cost(self), "job_id": str(self.job.job_id)}


LAUNCHERS = ("subprocess", "submitit-local", "slurm")  # --launcher


def add_launcher_flags(parser) -> None:
    """--launcher and the SLURM flags, for reproduce.py and study.py."""
    parser.add_argument("--launcher", default="subprocess", choices=LAUNCHERS,
                        help="how each stage runs: a subprocess here; one job through submitit on SLURM (slurm); or "
                             "submitit's local executor, the same code path without SLURM (submitit-local)")
    parser.add_argument("--slurm-partition", default=None, help="--launcher slurm: the partition")
    parser.add_argument("--slurm-time-min", type=int, default=None,
                        help="--launcher slurm or submitit-local: each stage's time limit in minutes (default 240)")
    parser.add_argument("--slurm-cpus", type=int, default=None,
                        help="--launcher slurm: CPUs a stage (default 2: a training stage's torch threads)")


def check_launcher(parser, opts) -> None:
    """parse_args' part: the one-line error for a SLURM flag without --launcher slurm, or a bad value (only the
    flags: summarize.py reads a recorded command back on any machine)."""
    given = [f for f in ("slurm_partition", "slurm_time_min", "slurm_cpus") if getattr(opts, f) is not None]
    allowed = {"slurm": set(given), "submitit-local": {"slurm_time_min"}}.get(opts.launcher, set())
    if set(given) - allowed:
        flag = sorted(set(given) - allowed)[0]
        parser.error(f"--{flag.replace('_', '-')} needs --launcher slurm (it is {opts.launcher})")
    for flag in ("slurm_time_min", "slurm_cpus"):
        if getattr(opts, flag) is not None and getattr(opts, flag) < 1:
            parser.error(f"--{flag.replace('_', '-')} {getattr(opts, flag)}: must be >= 1")


def make_executor(opts, run_dir: Path):
    """The launcher's submitit executor, or None for --launcher subprocess; the one-line error where submitit is
    not installed or SLURM's sbatch is not on this machine. Its jobs (logs/submitit/<job id>/) import
    common.runner by name: this checkout goes on their PYTHONPATH."""
    if opts.launcher == "subprocess":
        return None
    try:
        import submitit
    except ModuleNotFoundError:
        user_error(f"--launcher {opts.launcher} needs submitit, which is not installed (pip install -r requirements.txt)")
    if opts.launcher == "slurm" and not shutil.which("sbatch"):
        user_error("--launcher slurm: no sbatch on this machine's PATH (run it on the cluster's login node; "
                   "--launcher submitit-local runs the same jobs here)")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    executor = submitit.AutoExecutor(folder=run_dir / "logs" / "submitit" / "%j",
                                     cluster="slurm" if opts.launcher == "slurm" else "local")
    executor.update_parameters(timeout_min=opts.slurm_time_min or 240, cpus_per_task=opts.slurm_cpus or 2,
                               **({"slurm_partition": opts.slurm_partition} if opts.slurm_partition else {}))
    return executor


def run_stage(label: str, argv: list[str], log_dir: Path, tag: str = "reproduce") -> dict:
    """One stage now, its output echoed: its cost, or SystemExit naming its log where it fails."""
    running = Running(label, argv, log_dir, tag, echo=True)
    rc = running.process.wait()
    cost = running.cost()
    if rc != 0:
        raise SystemExit(f"[{tag}] {label} failed (exit {rc}); its output is in {running.log_path}")
    return cost


@dataclasses.dataclass
class Planned:
    label: str
    argv: list[str]  # the script and its flags
    inputs: list[Path]
    outputs: list[Path]
    done: Callable[[], str | None]  # why the stage need not run (its outputs stand), or None; asked when it is ready
    threads: int | None = None  # its torch threads and rollout workers, for the cost file
    workers: int | None = None


class StageRunner:
    """Plans the stages of one run directory, then runs them as a graph (run()), skipping those already done,
    and keeps what each cost (`stages`). A skipped stage keeps what it cost when it ran (from the previous cost
    file), so that reproduce.json always holds the whole pipeline's cost, however many invocations it took."""

    def __init__(self, run_dir: Path, common: list[str], cost_file: str = "reproduce.json", tag: str = "reproduce",
                 jobs: int = 1, executor=None):
        self.lock = hold_run_dir(run_dir)  # held as long as this runner: a second one here is refused
        self.run_dir, self.common, self.stages, self.tag, self.jobs = run_dir, common, [], tag, jobs
        self.executor = executor  # submitit's (make_executor), or None: each stage a subprocess here
        self.plan: list[Planned] = []
        self.earlier = {s["stage"]: s for s in (recorded(run_dir / cost_file) or {}).get("stages", [])
                        if not s.get("skipped") or "wall_s" in s}

    def skip(self, label: str, why: str) -> None:
        """A skipped stage keeps its cost from the previous cost file, or, where the invocation that ran it
        was killed before writing one, from what GNU time wrote when it ran (logs/<stage>.time; no commit)."""
        print(f"[{self.tag}] {label}: {why}, skipped")
        kept = {k: v for k, v in self.earlier.get(label, {}).items() if k in ("wall_s", "peak_rss_mb", "commit")}
        if "wall_s" not in kept:
            kept = time_file_cost(self.run_dir / "logs" / f"{label}.time")
        self.stages.append({"stage": label, "skipped": True, **kept})

    def stage(self, label, script, module, flags, outputs, config_path, stage_dir, inputs=(), complete=lambda: True):
        """Plan a stage, done already where its outputs exist, are newer than its inputs, and its config matches."""
        argv = self.common + ["--run-dir", str(stage_dir)] + flags
        args = module.parse_args(module.Args, module.PRESETS, argv)
        want = config_of(args)

        def done():
            if all(p.exists() for p in outputs) and comparable(recorded(config_path)) == want and complete() and \
                    min(p.stat().st_mtime for p in outputs) >= max([p.stat().st_mtime for p in inputs] + [0]):
                return f"done already ({config_path} matches)"
        self.plan.append(Planned(label, [script] + argv, list(inputs), list(outputs), done, args.torch_threads,
                                 getattr(args, "workers", None)))

    def evaluation(self, label, stage_dir, flags, inputs):
        """Plan evaluate.py in stage_dir, done already where its results are newer than every input (checkpoints,
        pooled seeds' episodes) and were written with the same config."""
        import evaluate
        argv = self.common + ["--run-dir", str(stage_dir)] + flags
        args = evaluate.parse_args(evaluate.Args, evaluate.PRESETS, argv)
        results, want = stage_dir / "eval" / "results.json", config_of(args)

        def done():
            if results.is_file() and results.stat().st_mtime > max(p.stat().st_mtime for p in inputs) and \
                    comparable((recorded(results) or {}).get("config")) == want:
                return "results are newer than every input"
        self.plan.append(Planned(label, ["evaluate.py"] + argv, list(inputs),
                                 [results, stage_dir / "eval" / "episodes.csv"], done, args.torch_threads, args.workers))

    def command(self, label, argv, inputs, outputs, done, threads=None, workers=None):
        """Plan any other stage (the export): its command, what it reads and writes, when it is done already."""
        self.plan.append(Planned(label, argv, list(inputs), list(outputs), done, threads, workers))

    def dependencies(self) -> dict[str, set[str]]:
        """{stage: the stages writing one of its inputs}: the graph."""
        writes = {p.resolve(): s.label for s in self.plan for p in s.outputs}
        return {s.label: {writes[p.resolve()] for p in s.inputs if p.resolve() in writes} - {s.label} for s in self.plan}

    def run(self, on_done: Callable[[dict], None] | None = None) -> None:
        """Every planned stage, each once the stages writing its inputs have finished, at most `jobs` at once; in
        the plan's order among those ready; on_done(its cost) as each one succeeds. SystemExit at the end where a
        stage failed (its dependants not run)."""
        needs = self.dependencies()
        pending, running, finished, failed, blocked = list(self.plan), {}, set(), {}, {}
        started = time.time()
        while pending or running:
            for stage in list(pending):
                if len(running) >= self.jobs:
                    break
                if needs[stage.label] & (set(failed) | set(blocked)):
                    pending.remove(stage)
                    blocked[stage.label] = sorted(needs[stage.label] & (set(failed) | set(blocked)))
                    print(f"[{self.tag}] {stage.label}: not run, it reads the outputs of {', '.join(blocked[stage.label])}")
                    continue
                if not needs[stage.label] <= finished:
                    continue
                pending.remove(stage)
                why = stage.done()
                if why:
                    self.skip(stage.label, why)
                    finished.add(stage.label)
                    continue
                if running:
                    print(f"[{self.tag}] {stage.label}: starting beside {', '.join(sorted(running))}", flush=True)
                logs = self.run_dir / "logs"
                running[stage.label] = (stage, Running(stage.label, stage.argv, logs, self.tag, echo=self.jobs == 1)
                                        if self.executor is None else
                                        Submitted(stage.label, stage.argv, logs, self.tag, self.executor),
                                        time.time() - started)
            if not running and pending and all(not needs[p.label] <= finished for p in pending):
                raise SystemExit(f"[{self.tag}] no stage can start: {', '.join(p.label for p in pending)} wait on each "
                                 f"other's outputs (a cycle in the plan)")
            time.sleep(POLL_S if running else 0)
            for label, (stage, proc, start_s) in list(running.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                del running[label]
                cost = {**proc.cost(), "start_s": round(start_s, 1), "end_s": round(time.time() - started, 1),
                        "threads": stage.threads, "workers": stage.workers}
                if rc != 0:
                    failed[label] = proc.log_path
                    print(f"[{self.tag}] {label} failed (exit {rc}); its output is in {proc.log_path}", flush=True)
                    continue
                self.stages.append(cost)
                finished.add(label)
                if on_done:
                    on_done(cost)
                print(f"[{self.tag}] {label}: done in {cost['wall_s']} s", flush=True)
        ran = [s for s in self.stages if "start_s" in s]
        for s in ran:  # the stages whose time overlapped this one's
            s["beside"] = [o["stage"] for o in ran if o is not s and o["start_s"] < s["end_s"] and s["start_s"] < o["end_s"]]
        if failed:
            raise SystemExit(f"[{self.tag}] {', '.join(failed)} failed (outputs in " +
                             ", ".join(map(str, failed.values())) + ")" +
                             (f"; not run for it: {', '.join(blocked)}" if blocked else ""))


def default_jobs() -> int:
    """--jobs' default: the cores this process may use, halved (each training stage runs two torch threads)."""
    return max(1, available_cores() // 2)
