"""Presets, not config frameworks: each stage's `Args` dataclass plus named presets.

`parse_args(Args, PRESETS)` reads `--preset NAME` first (default 'cpu'), takes that preset's
values as defaults, then lets every field be overridden by a flag of the same name
(`--total-steps 1000`; booleans as `--flag/--no-flag`). An unknown flag or preset is an error.
Each field's help text is the string literal under it in the dataclass (as CleanRL writes them).
"""
from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import fcntl
import inspect
import json
import os
import sys
import textwrap
import typing
from pathlib import Path

# Settings no output depends on (the recorded data, the weights and every episode are the same for any
# value: tests/test_workers.py): left out when a stage's recorded config is compared with what it would run now.
RESULT_NEUTRAL = ("workers",)


def available_cores() -> int:
    """The cores this process may use (os.sched_getaffinity: a container's or taskset's limit; else
    os.cpu_count()): the cpu preset's rollout workers, which --workers overrides."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def comparable(config: dict | None) -> dict | None:
    """A recorded (or expected) config without the RESULT_NEUTRAL settings."""
    return None if config is None else {k: v for k, v in config.items() if k not in RESULT_NEUTRAL}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def field_docs(args_cls) -> dict[str, str]:
    """{field name: the string literal that follows its definition in the class body}."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(args_cls)))
    body, docs = tree.body[0].body, {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            docs[node.target.id] = " ".join(str(nxt.value.value).split())
    return docs


class OneLineParser(argparse.ArgumentParser):
    """argparse with the project's rule for user errors: a bad flag or value is one line on stderr,
    `error: <prog>: <what argparse found>`, exit 2 (argparse's own form adds a usage block), and
    every flag's help shows its default."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        user_error(f"{self.prog}: {message} (see --help)")


def positive(kind):
    """An argparse type: a number of `kind` (int or float) above zero, or the one-line error."""
    def convert(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}")
        if not value > 0:
            raise argparse.ArgumentTypeError(f"{text} must be above 0")
        return value
    convert.__name__ = f"positive {kind.__name__}"
    return convert


def parse_args(args_cls, presets: dict[str, dict], argv=None, description: str = ""):
    pre = OneLineParser(add_help=False)
    pre.add_argument("--preset", default="cpu")
    known, _ = pre.parse_known_args(argv)
    if known.preset not in presets:
        user_error(f"--preset {known.preset!r} is not a preset; allowed: {', '.join(sorted(presets))}")
    defaults = presets[known.preset]
    names = {f.name for f in dataclasses.fields(args_cls)}
    unknown = set(defaults) - names
    if unknown:
        raise ValueError(f"preset {known.preset!r} sets unknown field(s) {sorted(unknown)}")
    parser = OneLineParser(description=description)
    parser.add_argument("--preset", default="cpu", choices=sorted(presets),
                        help="named set of defaults; any flag below overrides it")
    hints, docs = typing.get_type_hints(args_cls), field_docs(args_cls)
    for f in dataclasses.fields(args_cls):
        if f.name == "preset":
            continue
        default = defaults.get(f.name, f.default)
        kind = hints[f.name]
        help_text = docs.get(f.name, "").replace("%", "%%")  # argparse formats help with %: "25%" must stay text
        if kind is bool:
            parser.add_argument(_flag(f.name), default=default, action=argparse.BooleanOptionalAction, help=help_text)
        elif typing.get_origin(kind) in (tuple, list):
            item = typing.get_args(kind)[0]
            parser.add_argument(_flag(f.name), default=default, type=item, nargs="+", help=help_text)
        else:
            base = [a for a in typing.get_args(kind) if a is not type(None)]  # Optional[X] -> X
            convert = base[0] if base else kind
            parser.add_argument(_flag(f.name), default=default, type=convert, help=help_text)
    namespace = parser.parse_args(argv)
    if "workers" in names and namespace.workers < 1:
        user_error(f"--workers {namespace.workers}: must be >= 1 (rollout processes; the cpu preset uses the "
                   f"{available_cores()} cores this process may use)")
    values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in vars(namespace).items() if k in names}
    return args_cls(preset=namespace.preset, **{k: v for k, v in values.items() if k != "preset"})


def args_summary(args, presets: dict[str, dict], stage: str, full: str = "") -> str:
    """One line for the terminal at a stage's start: the preset and every value that differs from it.
    `full` names where every value is recorded (default: config_<stage>.json, written on success)."""
    defaults = {f.name: presets[args.preset].get(f.name, f.default) for f in dataclasses.fields(args)}
    changed = [f"{_flag(k)} {json.dumps(v) if not isinstance(v, str) else v}" for k, v in dataclasses.asdict(args).items()
               if k != "preset" and v != defaults[k] and not (isinstance(v, tuple) and list(v) == list(defaults[k]))]
    return (f"[{stage}] preset {args.preset}" + (f", changed: {' '.join(changed)}" if changed else ", no flags changed")
            + f" (every value: {full or f'config_{stage}.json, after success'})")


def user_error(message: str):
    """A user error (a bad flag value, a missing or mismatched file): one line on stderr, exit 2,
    no traceback. `message` names the value and what is allowed."""
    import sys
    print("error: " + " ".join(str(message).split()), file=sys.stderr)  # one line, whatever the message held
    raise SystemExit(2)


def check_at_least(bounds) -> None:
    """Each (flag, value, least) whose value is below its least is a user error: '--flag value: must be >= least'."""
    for flag, value, least in bounds:
        if value < least:
            user_error(f"{flag} {value}: must be >= {least}")


@contextlib.contextmanager
def user_errors():
    """Inside: a missing, truncated or mismatched input file (FileNotFoundError, NotADirectoryError,
    ValueError from the readers, which name the file and what was expected) is a user error: one
    line, exit 2, no traceback. Wrap only the reading of inputs, never training code."""
    try:
        yield
    except (FileNotFoundError, NotADirectoryError, ValueError) as exc:
        user_error(str(exc))


RUNNER_LOCK = ".runner.lock"  # in a run directory while a runner (reproduce.py, study.py) writes it
RUNNER_ENV = "OMNI_DISTILL_RUNNER"  # the runner's pid, in the environment of the stages it starts


def _locked_by(f) -> str | None:
    """Try the runner's lock on the open lock file f (an flock the operating system releases when its holder ends,
    however it ends): None where this process now holds it, else the holder's line 'pid N: command'."""
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        return f.read().strip() or "another process"
    return None


def _holder(lock: Path) -> str | None:
    """Who holds the runner's lock file: its line, or None where nobody does (or it cannot be opened to tell: a
    read-only run directory, which no runner writes)."""
    try:
        f = open(lock, "a+")
    except OSError:
        return None
    with f:  # closing it releases the lock where this process just took it
        return _locked_by(f)


def hold_run_dir(run_dir):
    """For a runner, before its first stage: the run directory's lock, or the one-line error (exit 2) naming the
    process that holds it. -> the open lock file: keep it (the lock lasts as long as this process)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    f = open(run_dir / RUNNER_LOCK, "a+")
    if holder := _locked_by(f):
        user_error(f"{run_dir} is being written by another runner ({holder}): one runner a run directory; wait for "
                   f"it or stop it")
    f.seek(0)
    f.truncate()
    f.write(f"pid {os.getpid()}: {' '.join([Path(sys.argv[0]).name, *sys.argv[1:]])}\n")
    f.flush()
    return f


def check_run_dir(path) -> None:
    """--run-dir must name a directory (or nothing yet, for a stage that creates it), and not one that a runner
    is writing (it, or a directory above it), unless this stage is that runner's."""
    if Path(path).exists() and not Path(path).is_dir():
        user_error(f"--run-dir {path} is a file, not a directory: name a run directory (e.g. runs/cpu)")
    for folder in [Path(path).absolute(), *Path(path).absolute().parents]:
        lock = folder / RUNNER_LOCK
        if lock.is_file() and (holder := _holder(lock)) and not holder.startswith(f"pid {os.environ.get(RUNNER_ENV)}:"):
            user_error(f"--run-dir {path}: a runner is writing {folder} ({holder}); wait for it, or run this stage "
                       f"elsewhere")
