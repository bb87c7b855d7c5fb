"""`liverscan bootstrap`: build whatever is missing of the embedded default library.

The library: 50 scripted demos at placement A (`liverscan demos generate`), a segmentation
dataset and a trained segmentation model (`liverscan seg-dataset`, `liverscan train seg`), an
enBIP model trained on the demos with that segmentation model (`liverscan train enbip`) and the
hand-eye calibration. Each step is skipped when its result is already there; progress is printed.
`make run` calls it before serving.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from server.errors import InvalidArgument

HELP = "build the missing parts of the default library: demos, segmentation and enBIP models"


def register(sub: Any, parents: list[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("bootstrap", parents=parents, help=HELP, description=HELP)
    p.add_argument("--demos", type=int, default=50, help="scripted demos at placement A (50)")
    p.add_argument("--jobs", type=int, default=2, help="demos recorded in parallel (default 2)")
    p.add_argument("--seg-frames", type=int, default=800, help="segmentation dataset frames")
    p.add_argument("--seed", type=int, default=0, help="library seed")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    p.set_defaults(func=_run)


def _say(msg: str) -> None:
    print(f"[bootstrap] {msg}", flush=True)


def _demo_count(data: Path) -> int:
    from server.sessions.library import SessionLibrary

    entries = SessionLibrary(data).list().sessions
    return sum(
        1 for e in entries if str(e.info.kind) == "demo" and str(e.info.source) == "scripted"
    )


def _call(argv: list[str]) -> None:
    from server.cli import main

    code = main(argv)
    if code != 0:
        raise InvalidArgument(f"`liverscan {' '.join(argv)}` failed with exit status {code}")


def _run(args: argparse.Namespace) -> int:
    import json

    data: Path = args.data
    done: dict[str, Any] = {}
    t0 = time.perf_counter()
    have = _demo_count(data)
    if have < args.demos:
        _say(f"recording {args.demos - have} scripted demos at placement A ({have} present)")
        _call(
            [
                "demos",
                "generate",
                "--data",
                str(data),
                "--count",
                str(args.demos - have),
                "--placement",
                "A",
                "--seed",
                str(args.seed + have),
                "--jobs",
                str(args.jobs),
            ]
        )
        done["demos"] = args.demos - have
    else:
        _say(f"{have} scripted demos present")
    from learner.seg.infer import SegModelError, latest_model

    try:
        seg = latest_model(data / "models")
        _say(f"segmentation model {seg.name} present")
    except SegModelError:
        if not (data / "datasets" / "seg" / "default" / "dataset.json").is_file():
            _say(f"simulating {args.seg_frames} segmentation training frames")
            _call(
                [
                    "seg-dataset",
                    "--data",
                    str(data),
                    "--frames",
                    str(args.seg_frames),
                    "--seed",
                    str(args.seed),
                    "--overwrite",
                ]
            )
        _say("training the segmentation network (UltraLight VM-UNet)")
        _call(["train", "seg", "--data", str(data), "--seed", str(args.seed)])
        seg = latest_model(data / "models")
        done["seg_model"] = seg.name
    from server.pipelines.scan_runner import enbip_dirs

    if not enbip_dirs(data):
        _say(f"fitting the enBIP model on the demos (image states from {seg.name})")
        from server.pipelines.train_enbip import train_enbip

        record = train_enbip(data, sessions="good", seg_model=str(seg), progress=_say)
        done["enbip_model"] = record["id"]
    else:
        _say(f"enBIP model {enbip_dirs(data)[-1].name} present")
    from server.pipelines.scan_runner import calibration_path, load_or_calibrate

    if not calibration_path(data).is_file():
        from sim.rig import SimRig

        _say("hand-eye calibration of the camera")
        with SimRig("A", seed=args.seed) as rig:
            _, record = load_or_calibrate(data, rig)
        _say(
            f"camera calibrated: {record['truth_error_mm']:.2f} mm / "
            f"{record['truth_error_deg']:.3f}° from the simulator's truth"
        )
        done["calibration"] = True
    done["wall_s"] = round(time.perf_counter() - t0, 1)
    _say("library complete" + (f" (built: {', '.join(done)})" if len(done) > 1 else ""))
    if args.json:
        print(json.dumps(done))
    return 0
