"""``fusion bench runtime``: the paper's Table I complete on this machine, stage by stage and as a whole chain.

One camera frame of the synthetic world (:func:`fusion_data.preprocess.benchmark.synthetic_input`: k = 40
Mid-40 scans from a detector flying a line, the default rig's 672x376 camera) goes through what ``fusion
detect`` runs per frame, each stage timed on its own and then the whole chain:

- pc_pre as the build runs it (:func:`fusion_data.dataset.frames.preprocessor` with the build's default
  up-sampling: discretized, gamma 0.1, l = 5);
- the detector's input as ``fusion detect`` makes it (the XYZ image quantised as the dataset stores it,
  letterbox into the network's size, normalisation);
- the network and NMS for each model preset, untrained (weights do not change the time), fused RGBXYZ,
  batch 1, through :func:`fusion_eval.runner.load_runner`: the checkpoint in PyTorch fp32, the same in bf16
  autocast, and the file ``fusion export`` writes in ONNX Runtime;
- Algorithm 1 (:func:`fusion_data.tracking.observation.observe`) on the target's box from the synthetic
  world's truth (its projected surface at the frame time: the box a perfect detector draws), the vEKF
  update, and the prediction at the twist's 100 Hz;
- the whole chain per frame (pc_pre, input, network + NMS, Algorithm 1, update) with each model's fastest
  backend, as frames per second.

Threads are what a user's run gets: torch's default, ONNX Runtime's default (one per physical core),
OpenCV's default; the numba kernels are serial. The report states the counts. Each row runs ``repeats``
times after one warm-up, but stops once its runs would exceed ``budget_s`` (at least 3 runs where
``repeats`` allows): the full model's rows run fewer times on a CPU, and every row says how many.

The paper's column is its Table I on the Jetson Xavier NX (the detector: 512x512, the full Gaussian
YOLOv3 on the Xavier's GPU; the vEKF rows are threads of its preprocessing process).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from functools import partial
from itertools import count
from pathlib import Path

import numpy as np
import torch
from fusion_eval.runner import Runner, load_runner
from fusion_train.benchmark import PAPER_XAVIER_NX_MS
from fusion_train.checkpoint import save_checkpoint
from fusion_train.config import ModelConfig
from fusion_train.data import Normalization, letterboxed, to_input
from fusion_train.decode import postprocess
from fusion_train.export import Int8Request, export
from fusion_train.model import build_model
from fusion_train.predict import autocast

from fusion_data.bench import BenchReport
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.format import quantize_xyz
from fusion_data.dataset.frames import preprocessor
from fusion_data.errors import ConfigError, StateError
from fusion_data.preprocess.accumulate import Scan
from fusion_data.preprocess.benchmark import PAPER_MS, synthetic_input
from fusion_data.preprocess.camera import CameraModel
from fusion_data.preprocess.pipeline import FramePreprocessor, FrameXYZ
from fusion_data.preprocess.trajectory import PoseTrajectory
from fusion_data.rig import Rig
from fusion_data.tracking.observation import Detection, Observation, observe
from fusion_data.tracking.vekf import VEKF, VEKFConfig

#: The paper's Table I (Jetson Xavier NX): the vEKF's prediction and update threads, in ms.
PAPER_VEKF_PREDICT_MS = 0.82
PAPER_VEKF_UPDATE_MS = 11.56
#: Goals on this machine: per stage an upper bound in ms, per model a whole-chain rate in frames per second.
PC_PRE_GOAL_MS = 10.0
PREDICT_GOAL_MS = 0.05
UPDATE_GOAL_MS = 1.0
CHAIN_GOAL_FPS = {"nano": 10.0, "full": 2.0}
#: The detector backends, in the order they are timed: name -> what the table calls it.
BACKENDS = {"fp32": "PyTorch fp32", "bf16": "PyTorch bf16 autocast", "onnx": "ONNX Runtime fp32",
            "int8": "ONNX Runtime int8"}
#: ``fusion detect``'s defaults: score threshold and NMS IoU.
CONF, NMS = 0.25, 0.45
#: The twist's period (the vEKF predicts at 100 Hz) and a twist with some yaw (the cost does not depend on it).
TWIST_PERIOD_NS = 10_000_000
TWIST = (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.02, 0.3]))


@dataclass
class StageRow:
    """One timed stage: median and inter-quartile range (ms) over ``runs``, the paper's time, the goal."""

    stage: str
    median_ms: float
    iqr_ms: float
    runs: int
    paper_ms: float | None = None
    goal: str = ""  # "<= 1 ms", ">= 10 frames/s", or none
    meets: bool | None = None  # whether the median meets the goal (None: no goal)
    frames_per_s: float = 0.0  # 1000 / median_ms


@dataclass
class SyntheticFrame:
    """The benchmark's camera frame: the scans and poses pc_pre reads, the image, the target's truth box."""

    scans: list[Scan]
    trajectory: PoseTrajectory
    t_ns: int
    rig: Rig
    image: np.ndarray  # BGR uint8 at the camera's size (noise: no stage's time depends on the content)
    detection: Detection
    T_world_lidar: np.ndarray  # the LiDAR's pose at the frame time (Algorithm 1's delay correction)


def synthetic_frame(k: int = 40, seed: int = 0) -> SyntheticFrame:
    """:func:`synthetic_input`'s frame, with the target's box from the same world's truth at the frame time."""
    from fusion_data.synth.camera import shape_surface_points
    from fusion_data.synth.scene import Scene
    from fusion_data.synth.world import build_world

    scans, trajectory, t_ns, rig = synthetic_input(k, seed)
    scene = Scene(build_world("GL", "line", seed, "field"))  # the world synthetic_input builds
    R, p = scene.body_pose("target", np.array([t_ns * 1e-9]))
    body = np.concatenate([shape_surface_points(s) for s in (scene.shapes[i] for i in scene.body_range["target"])
                           if s is not None])
    world = body @ R[0].T + p[0]
    T_world_lidar = trajectory.at(t_ns)[0] @ rig.extrinsics.T_body_lidar.matrix()
    lidar = (world - T_world_lidar[:3, 3]) @ T_world_lidar[:3, :3]
    proj = CameraModel.from_rig(rig.camera).project(lidar, rig.extrinsics.T_cam_lidar.matrix())
    if not proj.valid.all():
        raise StateError(f"the synthetic target (seed {seed}) is not in front of the camera at the frame time: "
                         "choose another seed")
    (x0, y0), (x1, y1) = proj.uv.min(axis=0), proj.uv.max(axis=0)
    image = np.random.default_rng(seed).integers(0, 256, (rig.camera.height, rig.camera.width, 3), np.uint8)
    return SyntheticFrame(scans, trajectory, t_ns, rig, image, Detection(x0, y0, x1, y1, 1.5, 1.5), T_world_lidar)


def _once(fn: Callable[[], object]) -> float:
    """Wall time of one call, ms."""
    t = time.perf_counter()
    fn()
    return (time.perf_counter() - t) * 1e3


def measure(fn: Callable[[], object], repeats: int, budget_s: float) -> tuple[float, float, int]:
    """(median ms, IQR ms, runs) after one warm-up call: ``repeats`` runs, fewer where they would exceed
    ``budget_s`` (judged by the first timed run) but at least ``min(repeats, 3)``, and only that first run
    where it alone exceeds the budget (bf16 emulated on a CPU without bf16 instructions: minutes a call)."""
    fn()  # kernels loaded, sessions and caches warm
    times = [_once(fn)]
    fit = int(budget_s * 1e3 / max(times[0], 1e-6))
    runs = min(repeats, max(3, fit) if fit else 1)
    times += [_once(fn) for _ in range(runs - 1)]
    q1, _, q3 = statistics.quantiles(times, n=4) if len(times) > 1 else (times[0], 0.0, times[0])
    return statistics.median(times), q3 - q1, len(times)


class Chain:
    """The per-frame stages of ``fusion detect`` on one :class:`SyntheticFrame`, each callable on its own."""

    def __init__(self, frame: SyntheticFrame, imgsz: tuple[int, int], k: int) -> None:
        self.frame, self.imgsz = frame, imgsz
        self.config = BuildConfig(k=k)
        self.pre: FramePreprocessor = preprocessor(frame.rig, self.config)
        self.T_cam_lidar = frame.rig.extrinsics.T_cam_lidar.matrix()
        self.norm = Normalization()
        self.ekf = VEKF(VEKFConfig.model_validate({"T_body_sensor": frame.rig.extrinsics.T_body_lidar}))
        self.xyz = self.pc_pre()
        self.observation = self.observe(self.xyz)
        self.update(self.observation)  # the filter's first fix: later updates fuse

    def pc_pre(self) -> FrameXYZ:
        """Accumulation, projection and up-sampling of the frame's scans."""
        f = self.frame
        return self.pre(f.scans, f.trajectory, f.t_ns)

    def network_input(self, xyz: FrameXYZ) -> torch.Tensor:
        """The (1, 6, H, W) input as ``fusion detect`` makes it: XYZ quantised as the dataset stores it,
        letterbox, normalise."""
        bgr, x, _, _ = letterboxed(self.frame.image, quantize_xyz(xyz.xyz, xyz.valid), np.zeros((0, 5)), self.imgsz)
        return torch.from_numpy(to_input(bgr, x, "fused", self.norm)[None])

    @staticmethod
    def detect(runner: Runner, images: torch.Tensor) -> np.ndarray:
        """The network's decoded rows and NMS at ``fusion detect``'s thresholds: (M, 10) detections."""
        with torch.no_grad():
            rows = runner.decoded(images)
        return postprocess(rows, CONF, NMS)[0].float().cpu().numpy()

    def observe(self, xyz: FrameXYZ) -> Observation:
        """Algorithm 1 on the truth box, with the delay correction from the cloud's time to the frame's."""
        T_S_Sj = np.linalg.inv(self.frame.T_world_lidar) @ xyz.cloud.T_world_lidar
        obs = observe(xyz.cloud.points, self.frame.detection, self.pre.camera, self.T_cam_lidar, T_S_Sj=T_S_Sj)
        if not isinstance(obs, Observation):
            raise StateError(f"Algorithm 1 found no target in the synthetic frame's truth box: {obs.reason}")
        return obs

    def update(self, obs: Observation) -> None:
        """The vEKF update with Algorithm 1's estimate at the frame time."""
        self.ekf.update(self.frame.t_ns, obs.position, obs.covariance)

    def whole(self, runner: Runner) -> None:
        """One frame through every stage: pc_pre, input, network + NMS, Algorithm 1, the update."""
        xyz = self.pc_pre()
        self.detect(runner, self.network_input(xyz))
        self.update(self.observe(xyz))

    def predictor(self) -> Callable[[], None]:
        """One vEKF prediction per call, 10 ms of twist after the last (a filter of its own, started at the
        frame's estimate)."""
        ekf = VEKF(self.ekf.config)
        ekf.update(self.frame.t_ns, self.observation.position, self.observation.covariance)
        clock: Iterator[int] = count(self.frame.t_ns + TWIST_PERIOD_NS, TWIST_PERIOD_NS)
        return lambda: ekf.predict(next(clock), *TWIST)


def _bf16(runner: Runner) -> Runner:
    """The checkpoint's runner with its network under bf16 autocast (CPU: bfloat16)."""
    def decoded(images: torch.Tensor) -> torch.Tensor:
        with autocast(runner.device, True):
            return runner.decoded(images).float()

    return dataclasses.replace(runner, kind="checkpoint (bf16 autocast)", decoded=decoded)


def model_runners(model: str, imgsz: tuple[int, int], folder: Path, seed: int = 0,
                  backends: Sequence[str] = tuple(BACKENDS), calibration: torch.Tensor | None = None
                  ) -> dict[str, Runner]:
    """The untrained fused model of preset ``model`` per backend of ``backends`` (of :data:`BACKENDS`): a
    checkpoint written to ``folder``, loaded as ``fusion detect`` loads it, and (for ONNX Runtime) its
    ``fusion export`` ONNX file; int8 calibrated (min-max) on the network input ``calibration``: an untrained
    model's ranges, but the time of int8 kernels does not depend on them (an untrained model's constant
    tensors have no percentile histogram)."""
    from fusion_data.config import load_model, resolve_preset

    cfg = load_model(ModelConfig, resolve_preset("model", model))
    if calibration is None:
        calibration = torch.rand(1, 6, imgsz[1], imgsz[0], generator=torch.Generator().manual_seed(seed))
    torch.manual_seed(seed)
    net = build_model(cfg, "fused", 1).eval()
    ckpt = folder / f"{cfg.name}.pt"
    save_checkpoint(ckpt, {"model": cfg.model_dump(mode="json"), "modality": "fused", "classes": ["target"],
                           "normalization": Normalization().to_dict(), "anchors": [list(a) for a in cfg.anchors],
                           "imgsz": list(imgsz), "state_dict": net.state_dict()})
    fp32 = load_runner(ckpt)
    int8 = Int8Request(None, method="minmax", inputs=(calibration.numpy(),))
    makers: dict[str, Callable[[], Runner]] = {
        "fp32": lambda: fp32, "bf16": lambda: _bf16(fp32),
        "onnx": lambda: load_runner(export(ckpt, "onnx", folder / f"{cfg.name}.onnx").path),
        "int8": lambda: load_runner(export(ckpt, "onnx", folder / f"{cfg.name}.int8.onnx", int8=int8).path)}
    return {b: makers[b]() for b in backends}


def _row(stage: str, timing: tuple[float, float, int], paper_ms: float | None = None, max_ms: float | None = None,
         min_fps: float | None = None) -> StageRow:
    """A :class:`StageRow` with its goal (an upper bound in ms, or a lower bound in frames per second)."""
    median, iqr, runs = timing
    fps = 1e3 / median
    if max_ms is not None:
        return StageRow(stage, median, iqr, runs, paper_ms, f"<= {max_ms:g} ms", median <= max_ms, fps)
    if min_fps is not None:
        return StageRow(stage, median, iqr, runs, paper_ms, f">= {min_fps:g} frames/s", fps >= min_fps, fps)
    return StageRow(stage, median, iqr, runs, paper_ms, frames_per_s=fps)


def frame_rows(chain: Chain, repeats: int, budget_s: float) -> list[StageRow]:
    """The stages that do not depend on the model: pc_pre, the detector's input, Algorithm 1, the vEKF update
    alone and with Algorithm 1 (the paper's update thread), the prediction."""
    xyz, obs, cfg, (w, h) = chain.xyz, chain.observation, chain.config, chain.imgsz
    return [
        _row(f"pc_pre ({cfg.method}, gamma {cfg.gamma:g}, l = {cfg.kernel}, k = {chain.pre.k})",
             measure(chain.pc_pre, repeats, budget_s), PAPER_MS.get(f"{cfg.method} {cfg.gamma:g}"),
             max_ms=PC_PRE_GOAL_MS),
        _row(f"detector input (XYZ quantised as stored, letterbox to {w}x{h}, normalisation)",
             measure(lambda: chain.network_input(xyz), repeats, budget_s)),
        _row("Algorithm 1 (observe, truth box)", measure(lambda: chain.observe(xyz), repeats, budget_s)),
        _row("vEKF update alone", measure(lambda: chain.update(obs), repeats, budget_s)),
        _row("vEKF update thread: Algorithm 1 + update", measure(lambda: chain.update(chain.observe(xyz)),
                                                                 repeats, budget_s),
             PAPER_VEKF_UPDATE_MS, max_ms=UPDATE_GOAL_MS),
        _row("vEKF prediction thread: one prediction", measure(chain.predictor(), repeats, budget_s),
             PAPER_VEKF_PREDICT_MS, max_ms=PREDICT_GOAL_MS),
    ]


def model_rows(chain: Chain, model: str, runners: dict[str, Runner], repeats: int,
               budget_s: float) -> tuple[list[StageRow], str]:
    """The network + NMS per backend, then the whole chain with the fastest; the rows and that backend."""
    images = chain.network_input(chain.xyz)
    paper = PAPER_XAVIER_NX_MS if model == "full" else None
    rows = [_row(f"detector {model}, {BACKENDS[backend]} (network + NMS)",
                 measure(partial(chain.detect, runner, images), repeats, budget_s), paper)
            for backend, runner in runners.items()]
    best = min(zip(runners, rows, strict=True), key=lambda pair: pair[1].median_ms)[0]
    rows.append(_row(f"whole chain per frame, {model} ({BACKENDS[best]})",
                     measure(lambda: chain.whole(runners[best]), repeats, budget_s),
                     min_fps=CHAIN_GOAL_FPS.get(model)))
    return rows, best


def machine() -> dict[str, object]:
    """The processor, the threads each library runs with in this process, and the load average of the last
    minute when it is asked (other work on the cores slows the multi-threaded rows most)."""
    import cv2
    import numba
    import onnxruntime

    return {"processor": _cpu_name(), "cpus": os.cpu_count(),
            "cpus_usable": len(os.sched_getaffinity(0)), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "bf16_native": _bf16_native(), "onnxruntime": onnxruntime.__version__,
            "onnxruntime_threads": "default (one per physical core)",
            "opencv_threads": cv2.getNumThreads(), "numba_threads": numba.get_num_threads(),
            "python": platform.python_version(), "load_average_1min": os.getloadavg()[0]}


def _cpu_name() -> str:
    """The processor's model name (Linux's /proc/cpuinfo), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    except OSError:
        names = []
    return names[0] if names else platform.processor() or platform.machine()


def _bf16_native() -> bool | None:
    """Whether oneDNN runs bf16 natively here (AVX512-BF16 or AMX; else torch emulates it, far slower than
    fp32); None where this torch build cannot tell."""
    probe = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return None if probe is None else bool(probe())


def format_table(rows: list[StageRow]) -> str:
    """Markdown table: stage, this machine's median (IQR) and runs, the paper's ms, the goal and whether met."""
    lines = ["| stage | this machine: median ms (IQR) | runs | paper ms (Jetson Xavier NX) | goal | met |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        value = f"{r.median_ms:.3f} ({r.iqr_ms:.3f})" if r.median_ms < 1 else f"{r.median_ms:.2f} ({r.iqr_ms:.2f})"
        if r.goal.endswith("frames/s"):
            value += f" = {r.frames_per_s:.1f} frames/s"
        paper = f"{r.paper_ms:.2f}" if r.paper_ms is not None else "-"
        met = "-" if r.meets is None else ("yes" if r.meets else "no")
        lines.append(f"| {r.stage} | {value} | {r.runs} | {paper} | {r.goal or '-'} | {met} |")
    return "\n".join(lines)


def runtime_report(repeats: int = 20, models: Sequence[str] = ("nano", "full"), seed: int = 0,
                   imgsz: tuple[int, int] = (512, 512), k: int = 40, budget_s: float = 5.0,
                   backends: Sequence[str] = tuple(BACKENDS),
                   say: Callable[[str], None] | None = None) -> BenchReport:
    """``fusion bench runtime``: every stage of the per-frame chain and the whole chain on this machine, next to
    the paper's Table I and the goals (see the module docstring); ``say`` hears what is being timed.

    Raises:
        ConfigError: no backend, or one not in :data:`BACKENDS`.
        StateError: the synthetic target is not in view for ``seed``, or Algorithm 1 misses it.
    """
    unknown = [b for b in backends if b not in BACKENDS]
    if unknown or not backends:
        raise ConfigError(f"--backends {','.join(backends)!r}: expected some of {', '.join(BACKENDS)}")
    tell = say or (lambda _: None)
    m = machine()  # before the run: the load of other work, not of this one
    tell(f"simulating {k} LiDAR scans of the synthetic world; timing pc_pre, Algorithm 1 and the vEKF ...")
    chain = Chain(synthetic_frame(k, seed), imgsz, k)
    rows = frame_rows(chain, repeats, budget_s)
    best: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for model in models:
            tell(f"timing the {model} model ({', '.join(backends)}) and the whole chain with it ...")
            runners = model_runners(model, imgsz, Path(tmp), seed, backends, chain.network_input(chain.xyz))
            model_part, best[model] = model_rows(chain, model, runners, repeats, budget_s)
            rows += model_part
    obs, frame = chain.observation, chain.frame
    meta = {"repeats": repeats, "budget_s": budget_s, "models": list(models), "backends": list(backends),
            "seed": seed, "k": k, "imgsz": list(imgsz), "frame": [frame.rig.camera.width, frame.rig.camera.height],
            "cloud_points": len(chain.xyz.cloud.points), "machine": m}
    target = {"box": [frame.detection.x0, frame.detection.y0, frame.detection.x1, frame.detection.y1],
              "box_points": obs.box_points, "cluster_points": obs.cluster_points, "depth_m": obs.depth_m}
    lines = [_header(meta, obs), format_table(rows)]
    if "bf16" in backends and m["bf16_native"] is False:
        lines.append("bf16 is emulated on this CPU (no AVX512-BF16 or AMX): its rows are what autocast costs here, "
                     "not what bf16 hardware gives (--backends fp32,onnx,int8 leaves them out)")
    return BenchReport(meta, rows, lines, {"best_backend": best, "target": target})


def _header(meta: dict, obs: Observation) -> str:
    """The line above the table: the frame, the detector's setting, the threads and the runs."""
    m = meta["machine"]
    return (f"per camera frame: synthetic {meta['frame'][0]}x{meta['frame'][1]} frame, k = {meta['k']} Mid-40 "
            f"scans ({meta['cloud_points']} points), target box {obs.box_points} points ({obs.cluster_points} in "
            f"the target); fused RGBXYZ detector, batch 1, untrained; torch {m['torch_threads']} threads, ONNX "
            f"Runtime default threads, {m['cpus_usable']} CPUs (load average {m['load_average_1min']:.1f} before "
            f"the run); median (IQR) of up to {meta['repeats']} runs after a warm-up, each row stopped at "
            f"{meta['budget_s']:g} s of runs (runs column)")
