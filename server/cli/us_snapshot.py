"""`liverscan us-snapshot`: PNG frames of the simulated ultrasound for a quick look.

Writes, into `--out` (default `<data>/reports/us-snapshot/`): the ground-truth left-lobe
standard plane (with and without the liver mask outlined), a no-contact frame, a low-force
(partially coupled) frame, a rib shadow, bowel gas on the search path, the start, middle and end
of a scripted demonstration, and `overview.png` with all of them side by side.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from server.dataroot import DataRoot

HELP = "write PNG frames of the simulated ultrasound (standard plane, no contact, rib shadow, demo)"


def register(sub: Any, parents: list[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("us-snapshot", parents=parents, help=HELP, description=HELP)
    p.add_argument(
        "--out", type=Path, default=None, help="output folder (default <data>/reports/us-snapshot/)"
    )
    p.add_argument("--placement", default="A", help="phantom placement: A, B or x_m,y_m,yaw_deg")
    p.add_argument("--seed", type=int, default=0, help="speckle and scripted-demo seed")
    p.add_argument("--json", action="store_true", help="print the written files as JSON")
    p.set_defaults(func=_run)


def _outlined(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    rgb = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(rgb, contours, -1, (80, 220, 80), 1)
    return rgb


def _run(args: argparse.Namespace) -> int:
    from sim.phantom import Phantom
    from sim.sonographer import scripted_demo
    from sim.ultrasound import UltrasoundSim

    out: Path = args.out or DataRoot(args.data).report("us-snapshot")
    phantom = Phantom(args.placement)  # a bad placement: PlacementError, shown by `liverscan`
    out.mkdir(parents=True, exist_ok=True)
    us = UltrasoundSim(phantom, seed=args.seed)
    sagittal = phantom.longitudinal_orientation_base(0.0)
    T_std = phantom.standard_plane_base()
    demo = scripted_demo(phantom, seed=args.seed, us=us)
    mid = len(demo.t_s) // 2
    shots = {
        "standard_plane": T_std,
        "no_contact": phantom.standard_plane_base(indentation_m=-0.02),
        "low_force": phantom.probe_on_skin_base(0.06, 0.0, sagittal, indentation_m=0.0025),
        "rib_shadow": phantom.probe_on_skin_base(0.15, -0.115, sagittal),
        "bowel_gas": phantom.probe_on_skin_base(0.04, 0.0, sagittal),
        "demo_start": demo.T_base_probe[0],
        "demo_middle": demo.T_base_probe[mid],
        "demo_end": demo.T_base_probe[-1],
    }
    written: list[str] = []
    tiles = []
    for name, T in shots.items():
        f = us.frame(T)
        path = out / f"{name}.png"
        cv2.imwrite(str(path), f.image)
        written.append(str(path))
        tile = _outlined(f.image, f.liver_mask)
        if name == "standard_plane":
            mpath = out / "standard_plane_mask.png"
            cv2.imwrite(str(mpath), tile)
            written.append(str(mpath))
        label = f"{name} ({f.coupled_fraction:.2f} coupled)"
        cv2.putText(tile, label, (4, 250), cv2.FONT_HERSHEY_PLAIN, 0.8, (0, 200, 255), 1)
        tiles.append(tile)
    rows = [np.hstack(tiles[i : i + 4]) for i in range(0, len(tiles), 4)]
    overview = out / "overview.png"
    cv2.imwrite(str(overview), np.vstack(rows))
    written.append(str(overview))
    if args.json:
        print(json.dumps({"files": written, "demo_seed": args.seed, "demo_s": demo.duration_s}))
    else:
        for w in written:
            print(w)
    return 0
