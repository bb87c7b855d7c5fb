"""The embedded default library, built from its parts where missing.

The parts, in order: scripted demos at placement A (`demos.generate_demos`), a segmentation
dataset (`seg_dataset.generate`) and network (`train_seg`), an enBIP model fitted on the demos
with that network's image states (`train_enbip`), and the hand-eye calibration of the camera
(`scan_runner.load_or_calibrate`). Each part is skipped when its result is there. Progress is
reported per part, each part's first message naming it ("<part>: ..." for what follows within
it); cancellation is checked between parts and, within the training, per batch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from server.dataroot import DataRoot
from server.errors import BadArgument, NotFound, ServerError
from server.pipelines.progress import CancelToken, Progress, check, scaled
from server.pipelines.train_enbip import TrainEnbipConfig, train_enbip
from server.pipelines.train_seg import TrainSegConfig, train_seg

PLACEMENT = "A"
DATASET = "default"
# share of the whole build each part takes (roughly its share of the time on a laptop CPU)
SPANS = {"demos": (0.0, 0.3), "dataset": (0.3, 0.4), "seg": (0.4, 0.9), "enbip": (0.9, 0.97)}


@dataclass(frozen=True)
class BootstrapConfig:
    """What the default library holds.

    Attributes:
        demos: Scripted demos at placement A.
        jobs: Demos recorded in parallel processes.
        seg_frames: Frames of the segmentation dataset.
        seed: Seed of the library (demos, dataset, training, calibration).

    Raises:
        BadArgument: a count below 1.
    """

    demos: int = 50
    jobs: int = 2
    seg_frames: int = 800
    seed: int = 0

    def __post_init__(self) -> None:
        for label, value in (
            ("demos", self.demos),
            ("parallel jobs", self.jobs),
            ("segmentation frames", self.seg_frames),
        ):
            if value < 1:
                raise BadArgument(f"{label} must be at least 1, got {value}")


def scripted_demo_count(root: DataRoot) -> int:
    """Scripted demo sessions in the library (reading only)."""
    from server.sessions.library import SessionLibrary

    entries = SessionLibrary(root.path).list().sessions
    return sum(
        1 for e in entries if str(e.info.kind) == "demo" and str(e.info.source) == "scripted"
    )


def _part(progress: Progress | None, span: tuple[float, float], title: str) -> Progress:
    """Progress of one part: its title first, then `title: <inner message>` within the span."""
    inner = scaled(progress, *span)
    inner(0.0, title)

    def report(fraction: float, message: str) -> None:
        inner(fraction, f"{title}: {message}")

    return report


def _record_demos(
    root: DataRoot,
    config: BootstrapConfig,
    have: int,
    progress: Progress,
    cancel: CancelToken | None,
) -> int:
    from server.pipelines.demos import DemosConfig, generate_demos

    count = config.demos - have
    report = generate_demos(
        root,
        DemosConfig(count=count, placement=PLACEMENT, seed=config.seed + have, jobs=config.jobs),
        progress=progress,
        cancel=cancel,
    )
    if report.failed:
        raise ServerError(
            f"{len(report.failed)} of {count} scripted demos could not be recorded "
            f"({report.failed[0]}); build the library again to retry them"
        )
    return len(report.paths)


def _seg_dataset(
    root: DataRoot, config: BootstrapConfig, progress: Progress, cancel: CancelToken | None
) -> None:
    from server.pipelines.seg_dataset import SegDatasetConfig, build_seg_dataset

    build_seg_dataset(
        root,
        SegDatasetConfig(frames=config.seg_frames, seed=config.seed, name=DATASET, overwrite=True),
        progress=progress,
        cancel=cancel,
    )


def bootstrap(
    root: DataRoot,
    config: BootstrapConfig,
    *,
    progress: Progress | None = None,
    cancel: CancelToken | None = None,
) -> dict[str, Any]:
    """Build the missing parts of the default library.

    Returns:
        What was built: `demos` (count), `seg_model`, `enbip_model` (ids), `calibration`
        (True), each only when built, and `wall_s`.

    Raises:
        ServerError: a part failed (its message says which and why).  Cancelled: `cancel` set.
    """
    root = root if isinstance(root, DataRoot) else DataRoot(root)
    report = progress or (lambda fraction, message: None)
    done: dict[str, Any] = {}
    t0 = time.perf_counter()

    have = scripted_demo_count(root)
    if have < config.demos:
        part = _part(
            progress,
            SPANS["demos"],
            f"recording {config.demos - have} scripted demos at placement {PLACEMENT} "
            f"({have} present)",
        )
        _record_demos(root, config, have, part, cancel)
        done["demos"] = config.demos - have
    else:
        report(SPANS["demos"][1], f"{have} scripted demos present")
    check(cancel)

    try:
        seg = root.seg_model()
        report(SPANS["seg"][1], f"segmentation model {seg.name} present")
    except NotFound:
        if not (root.seg_dataset(DATASET) / "dataset.json").is_file():
            part = _part(
                progress,
                SPANS["dataset"],
                f"simulating {config.seg_frames} segmentation training frames",
            )
            _seg_dataset(root, config, part, cancel)
        check(cancel)
        part = _part(
            progress, SPANS["seg"], "training the segmentation network (UltraLight VM-UNet)"
        )
        result = train_seg(root, TrainSegConfig(seed=config.seed), progress=part, cancel=cancel)
        seg = root.seg_model(str(result["model"]))
        done["seg_model"] = seg.name
    check(cancel)

    enbip = root.enbip_models()
    if not enbip:
        part = _part(
            progress,
            SPANS["enbip"],
            f"fitting the enBIP model on the demos (image states from {seg.name})",
        )
        record = train_enbip(
            root,
            TrainEnbipConfig(sessions="good", seg_model=str(seg)),
            progress=part,
            cancel=cancel,
        )
        done["enbip_model"] = record["id"]
    else:
        report(SPANS["enbip"][1], f"enBIP model {enbip[-1].name} present")
    check(cancel)

    if not root.calibration.is_file():
        from server.pipelines.scan_runner import load_or_calibrate
        from sim.rig import SimRig

        report(SPANS["enbip"][1], "hand-eye calibration of the camera")
        with SimRig(PLACEMENT, seed=config.seed) as rig:
            _, record = load_or_calibrate(root.path, rig)
        report(
            0.99,
            f"camera calibrated: {record['truth_error_mm']:.2f} mm / "
            f"{record['truth_error_deg']:.3f}° from the simulator's truth",
        )
        done["calibration"] = True
    built = ", ".join(done)
    done["wall_s"] = round(time.perf_counter() - t0, 1)
    report(1.0, "library complete" + (f" (built: {built})" if built else ""))
    return done
