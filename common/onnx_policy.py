"""Exported policies driven through ONNX Runtime, as a robot would run them (export_onnx.py writes
the files; evaluate.py --backend onnx and the export's closed-loop check drive them).

The student runs in its streaming form, one session run per control step: `<name>_step[_fp16].onnx`
takes the newest preprocessed frame (1, C, H, V*W), the cached embeddings of the T - 1 steps before
(1, T-1, V*D) and the last T goals (1, T, 2) -> action (1, 3), z2 and the frame's embedding (1, V*D),
which the caller caches for the next steps (an episode's first step runs it twice: once for the
embedding that pads the window). The
teacher is one model, `teacher[_fp16].onnx`: omni depth (1, 1, H, 4W), its last K goals (1, K, 2) ->
action, z1, driven by `common.teacher.TeacherStream`, which keeps the goal history.
Inputs and outputs are float32 in every precision; preprocessing is `common.student` /
`common.teacher`'s, in numpy/torch on the robot side.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from common.student import StreamingWindow
from common.teacher import TeacherStream


def ort_session(path, threads: int = 1, providers=None, spinning: bool = True, pool_cpus: str = ""):
    """An ONNX Runtime session with `threads` intra-op threads (1: the caller's thread alone, no pool);
    spinning=False makes the pool's threads sleep as soon as a run ends instead of spinning for more
    work (ONNX Runtime's default), which matters when two sessions run one after the other.
    pool_cpus pins the pool's threads (threads - 1 of them; the caller's thread is the caller's to pin):
    ONNX Runtime's session.intra_op_thread_affinities, e.g. "2" = the second logical CPU (1-based)."""
    import onnxruntime as ort
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ONNX model {path} does not exist (run export_onnx.py first)")
    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    if not spinning:
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if pool_cpus:
        options.add_session_config_entry("session.intra_op_thread_affinities", pool_cpus)
    return ort.InferenceSession(str(path), options, providers=providers or ["CPUExecutionProvider"])


class BoundRun:
    """A session run with its inputs and outputs bound once (ONNX Runtime's IOBinding): no allocation per
    run. run(feeds) copies each input into its bound buffer and returns copies of the outputs, in the
    session's output order. At a robot's control period this is the lowest-tail way to run the step on
    the caller's thread (README, the export's fifth look). Fixed shapes: the first feeds' shapes."""

    def __init__(self, session, feeds: dict):
        import onnxruntime as ort
        self.session, self.binding = session, session.io_binding()
        self.inputs = {name: np.array(array, np.float32) for name, array in feeds.items()}  # the bound buffers
        for name, buffer in self.inputs.items():
            self.binding.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(buffer))
        result = session.run(None, self.inputs)  # the outputs' shapes for these inputs
        self.outputs = [np.empty_like(r) for r in result]
        for out, buffer in zip(session.get_outputs(), self.outputs):
            self.binding.bind_ortvalue_output(out.name, ort.OrtValue.ortvalue_from_numpy(buffer))

    def run(self, feeds: dict) -> list[np.ndarray]:
        for name, array in feeds.items():
            np.copyto(self.inputs[name], array)
        self.session.run_with_iobinding(self.binding)
        return [buffer.copy() for buffer in self.outputs]


def suffix(precision: str) -> str:
    if precision not in ("fp32", "fp16"):
        raise ValueError(f"precision {precision!r} is not one of ('fp32', 'fp16')")
    return "" if precision == "fp32" else "_fp16"


class OnnxStudentPolicy(StreamingWindow):
    """The exported streaming student, same interface as common.student.WindowPolicy:
    reset(); act(rgb, depth, goal_local) -> (3,). One session, the step file, on the caller's thread
    (threads = 1) with its inputs and outputs bound once (BoundRun) after the first step. A student with
    --memory episode exports a step with its LSTM state in and out (h, c): kept here, zeros after reset()."""

    def __init__(self, export_dir, name: str, modality: str, view: str, window: int, max_depth: float,
                 precision: str = "fp32", threads: int = 1):
        self.session = ort_session(Path(export_dir) / f"{name}_step{suffix(precision)}.onnx", threads)
        shapes = {i.name: i.shape for i in self.session.get_inputs()}
        self.stateful = "h" in shapes
        self.state_shape = shapes["h"] if self.stateful else None  # (1, 1, z)
        self.embedding_dim = None if self.stateful else shapes["cached_embeddings"][2]
        self.outputs = [o.name for o in self.session.get_outputs()]
        self.bound = None  # BoundRun, bound on the first step's shapes
        super().__init__(modality, view, window, max_depth)

    def reset(self) -> None:
        super().reset()
        self.state = None  # the stateful step's (h, c)

    def act(self, rgb: np.ndarray, depth: np.ndarray, goal_local) -> np.ndarray:
        if not self.stateful:
            return super().act(rgb, depth, goal_local)
        frame, goal = self.inputs(rgb, depth, goal_local)
        if self.state is None:  # an episode's start
            self.state = (np.zeros(self.state_shape, np.float32),) * 2
        feeds = {"frame": frame, "goal": goal, "h": self.state[0], "c": self.state[1]}
        if self.bound is None:
            self.bound = BoundRun(self.session, feeds)
        result = dict(zip(self.outputs, self.bound.run(feeds)))
        self.state = (result["h_next"], result["c_next"])
        return result["action"][0].astype(np.float32)

    def step(self, frame: np.ndarray, cached: list, goals: np.ndarray):
        cached = np.stack(cached, 1) if cached else np.zeros((1, 0, self.embedding_dim), np.float32)
        feeds = {"frame": frame, "cached_embeddings": cached, "goals": goals}
        if self.bound is None:
            self.bound = BoundRun(self.session, feeds)
        result = dict(zip(self.outputs, self.bound.run(feeds)))
        return result["action"], result["embedding"]

    def encode(self, frame: np.ndarray) -> np.ndarray:  # an episode's first step: the embedding that pads the window
        padding = [np.zeros((1, self.embedding_dim), np.float32)] * (self.window - 1)
        return self.step(frame, padding, np.zeros((1, self.window, 2), np.float32))[1]


class OnnxTeacherPolicy(TeacherStream):
    """The exported teacher, same interface as common.teacher.TorchTeacherStream:
    reset(); act(rgb, depth, goal_local) -> (3,). `goal_history` is the checkpoint's K; an ONNX file
    exported for another goal input is refused by name."""

    def __init__(self, export_dir, max_depth: float, goal_history: int, precision: str = "fp32", threads: int = 1):
        path = Path(export_dir) / f"teacher{suffix(precision)}.onnx"
        self.session = ort_session(path, threads)
        goal_shape = next(i.shape for i in self.session.get_inputs() if i.name in ("goals", "goal"))
        exported = goal_shape[1] if len(goal_shape) == 3 else None
        if exported != goal_history:
            raise ValueError(f"{path} takes goals {goal_shape} (" + (f"the last {exported} goals" if exported else
                             "one goal position: exported before goal_history existed") + f"), but teacher.pt takes the "
                             f"last {goal_history} goals (1, {goal_history}, 2); re-export it (python export_onnx.py "
                             f"--run-dir {Path(export_dir).parent})")
        super().__init__(goal_history, max_depth)

    def run(self, omni: np.ndarray, goals: np.ndarray) -> np.ndarray:
        return self.session.run(["action"], {"omni_depth": omni, "goals": goals})[0][0]
