"""Simulate B-mode frames with ground-truth liver masks for training.

Probe poses are sampled the way the scans visit them (Sec. 2.1, 3.2): along the S1 search path
up the midline from the navel, around the left-lobe standard plane where the demos end, at
several contact depths (forces) including partial coupling, over placements A, B and random
ones, patient scales and breathing phases; plus frames caudal of the liver (no liver) and with
the probe lifted off the skin (no coupling: only the receiver's noise, no liver). The frames go to
`<data>/datasets/seg/<name>/` (see `learner.seg.data`), written aside and moved in place when
complete, so a cancelled or failed build leaves the previous dataset (or none) as it was.
"""

from __future__ import annotations

import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from learner.seg.data import DATASET_JSON, SegDatasetWriter
from server.dataroot import DataRoot
from server.errors import BadArgument, Conflict
from server.pipelines.progress import CancelToken, Progress, check
from sim.anatomy import STANDARD_PLANE_TILT_DEG, STANDARD_PLANE_X_M, STANDARD_PLANE_Y_M
from sim.phantom import Phantom
from sim.ultrasound import ProbeConfig, UltrasoundSim

# Fractions of the frame kinds; what is left over is the S1 search path.
KINDS: dict[str, float] = {"demo_region": 0.40, "no_liver": 0.10, "no_coupling": 0.05}
FRAMES_PER_PHANTOM = 16


def _rot(axis: int, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    R = np.eye(3)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _phantom(rng: np.random.Generator) -> tuple[Phantom, str]:
    u = rng.random()
    if u < 0.4:
        placement = "A"
    elif u < 0.7:
        placement = "B"
    else:
        placement = (
            f"{rng.uniform(-0.16, -0.06):.3f},{rng.uniform(0.26, 0.36):.3f},"
            f"{rng.uniform(-15, 15):.1f}"
        )
    ph = Phantom(
        placement,
        scale=float(rng.uniform(0.9, 1.1)),
        breathing_amplitude_mm=float(rng.uniform(0.0, 15.0)),
        breathing_period_s=4.0,
    )
    return ph, placement


def sample_pose(ph: Phantom, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """One probe pose T_base_probe (4, 4) and its kind, drawn like the scans visit poses."""
    u = rng.random()
    s = ph.scale
    yaw, roll = 0.0, 0.0
    if u < KINDS["demo_region"]:
        kind = "demo_region"
        x, y = rng.normal(STANDARD_PLANE_X_M, 0.02), rng.normal(STANDARD_PLANE_Y_M, 0.01)
        tilt = rng.normal(STANDARD_PLANE_TILT_DEG, 5.0)
        yaw, roll = rng.normal(0.0, 8.0), rng.normal(0.0, 5.0)
    elif u < KINDS["demo_region"] + KINDS["no_liver"]:
        kind = "no_liver"
        x, y, tilt = rng.uniform(-0.08, 0.03), rng.uniform(-0.03, 0.05), rng.uniform(0, 10)
    elif u < sum(KINDS.values()):
        kind = "no_coupling"
        x, y, tilt = rng.uniform(0.0, 0.25), rng.uniform(-0.02, 0.04), rng.uniform(0, 20)
    else:
        kind = "search_path"
        x, y, tilt = rng.uniform(0.0, 0.25), rng.uniform(-0.01, 0.04), rng.uniform(0, 20)
        yaw = rng.normal(0.0, 4.0)
    if kind == "no_coupling":
        indentation = rng.uniform(-0.02, 0.0)
    elif rng.random() < 0.2:
        indentation = rng.uniform(0.0, 0.002)  # light touch: partial coupling
    else:
        indentation = rng.uniform(0.003, 0.012)  # working forces, ≈ 5-20 N
    R = ph.longitudinal_orientation_base(float(tilt)) @ _rot(2, float(yaw)) @ _rot(0, float(roll))
    T = ph.probe_on_skin_base(float(x) * s, float(y) * s, R, indentation_m=float(indentation))
    return T, kind


def generate(
    writer: SegDatasetWriter,
    *,
    frames: int,
    seed: int,
    receiver_noise: bool = True,
    progress: Progress | None = None,
    cancel: CancelToken | None = None,
) -> dict[str, int]:
    """Simulate `frames` frames into `writer`; returns the count of each frame kind.

    `progress` and `cancel` are called once per frame.
    """
    rng = np.random.default_rng(seed)
    counts: dict[str, int] = {}
    ph: Phantom | None = None
    sim: UltrasoundSim | None = None
    placement = ""
    for i in range(frames):
        check(cancel)
        if i % FRAMES_PER_PHANTOM == 0 or sim is None or ph is None:
            ph, placement = _phantom(rng)
            probe = None if receiver_noise else ProbeConfig(receiver_noise=0.0)
            sim = UltrasoundSim(ph, config=probe, seed=int(rng.integers(2**31)))
        T, kind = sample_pose(ph, rng)
        t_s = float(rng.uniform(0.0, ph.breathing_period_s))
        f = sim.frame(T, t_s=t_s)
        writer.add(
            f.image,
            f.liver_mask,
            group=i // FRAMES_PER_PHANTOM,
            kind=kind,
            placement=placement,
            coupled=float(f.coupled_fraction),
            has_liver=bool(f.liver_mask.any()),
        )
        counts[kind] = counts.get(kind, 0) + 1
        if progress is not None:
            progress((i + 1) / frames, f"frame {i + 1}/{frames}: {kind}")
    return counts


@dataclass(frozen=True)
class SegDatasetConfig:
    """What `build_seg_dataset` writes, validated once on construction.

    Attributes:
        frames: number of frames.
        seed: seed of poses, phantoms and speckle.
        receiver_noise: frames with the receiver's noise (`sim.ultrasound`); False: without
            it, as the simulator made them before 2026-12-22 (the shipped network's data).
        name: dataset name under `<data>/datasets/seg/` (or a folder).
        overwrite: replace a dataset already there.

    Raises:
        BadArgument: a setting out of range, naming it in words.
    """

    frames: int = 800
    seed: int = 0
    name: str = "default"
    overwrite: bool = False
    receiver_noise: bool = True

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise BadArgument(f"frames must be at least 1, got {self.frames}")
        if not self.name.strip():
            raise BadArgument("dataset name must not be empty")


@dataclass(frozen=True)
class SegDatasetReport:
    path: Path
    frames: int
    counts: dict[str, int]
    wall_s: float


def build_seg_dataset(
    root: DataRoot | str | Path,
    config: SegDatasetConfig,
    *,
    progress: Progress | None = None,
    cancel: CancelToken | None = None,
) -> SegDatasetReport:
    """Simulate a segmentation dataset into `<data>/datasets/seg/<name>/`.

    The frames are written to `<name>.part/` and moved in place once complete.

    Raises:
        Conflict: the folder already holds a dataset and `overwrite` is off.
        Cancelled: `cancel` was set (nothing is left behind).
    """
    data = root if isinstance(root, DataRoot) else DataRoot(root)
    target = data.seg_dataset(config.name)
    if (target / DATASET_JSON).exists() and not config.overwrite:
        raise Conflict(
            f"{target} already holds a dataset: choose another name, or overwrite to replace it"
        )
    part = target.with_name(target.name + ".part")
    shutil.rmtree(part, ignore_errors=True)
    t0 = time.perf_counter()
    try:
        writer = SegDatasetWriter(
            part,
            meta={
                "source": "sim.ultrasound",
                "seed": config.seed,
                "frames": config.frames,
                "frames_per_phantom": FRAMES_PER_PHANTOM,
                "kinds": KINDS,
                "receiver_noise": config.receiver_noise,
            },
        )
        counts = generate(
            writer,
            frames=config.frames,
            seed=config.seed,
            receiver_noise=config.receiver_noise,
            progress=progress,
            cancel=cancel,
        )
        writer.close()
        _move_in(part, target)
    finally:
        shutil.rmtree(part, ignore_errors=True)
    return SegDatasetReport(target, config.frames, counts, time.perf_counter() - t0)


def _move_in(part: Path, target: Path) -> None:
    """Replace the dataset files of `target` by those of `part`; `dataset.json` goes last, so a
    reader sees the old dataset, none, or the whole new one. Other files in `target` stay."""
    target.mkdir(parents=True, exist_ok=True)
    (target / DATASET_JSON).unlink(missing_ok=True)
    for old in target.glob("shard-*.npz"):
        old.unlink()
    for shard in sorted(part.glob("shard-*.npz")):
        shard.replace(target / shard.name)
    (part / DATASET_JSON).replace(target / DATASET_JSON)
