"""Fast set-up for the scan tests: scripted demos imaged by the ultrasound simulator directly
(no arm physics), stored as demo sessions through the real recorder.

Recording 50 demos through the arm takes minutes; the tests need a handful in seconds. Scans in
the tests use `seg_model="truth"` (`scan_runner.truth_masks`, the simulator's mask) in
place of a trained network, as `liverscan scan --seg-model truth` does.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from learner.image_state import image_state
from server.cli import main
from server.sessions import (
    LandmarkSource,
    Outcome,
    Recorder,
    SessionKind,
    SessionSource,
    TickSample,
)
from sim.phantom import Phantom
from sim.sonographer import scripted_demo
from sim.ultrasound import UltrasoundSim
from sim.ur3 import T_flange_probe


def record_fast_demos(data_root: Path, *, count: int = 8, placement: str = "A") -> list[Path]:
    """`count` scripted demos recorded as demo sessions (kind=demo, source=scripted)."""
    phantom = Phantom(placement)
    us = UltrasoundSim(phantom, seed=0)
    T_probe_flange = np.linalg.inv(T_flange_probe)
    paths = []
    for i in range(count):
        demo = scripted_demo(phantom, seed=100 + i, us=us)
        rec = Recorder.start(
            data_root,
            kind=SessionKind.DEMO,
            source=SessionSource.SCRIPTED,
            operator="test",
            placement=placement,
            landmarks_base=phantom.markers_base(),
            landmark_source=LandmarkSource.PHANTOM_TRUTH,
            drop_when_busy=False,
            durable=False,
        )
        for t, T in zip(demo.t_s, demo.T_base_probe, strict=True):
            frame = us.frame(T, t_s=float(t))
            mask = np.asarray(frame.liver_mask, dtype=bool)
            wrench = np.array([0.0, 0.0, 14.0, 0.0, 0.0, 0.0])
            rec.on_tick(
                TickSample(
                    t_s=float(t),
                    T_base_probe=T,
                    T_base_flange=T @ T_probe_flange,
                    wrench_raw=wrench,
                    wrench_filtered=wrench,
                    in_contact=True,
                    liver_mask=mask,
                    image_state=image_state(mask),
                    pose_command=T,
                    admittance_force_n=14.0,
                )
            )
        paths.append(rec.finish(outcome=Outcome.GOOD).path)
    return paths


_LIBRARIES: dict[int, Path] = {}


def fast_library(tmp_path_factory: pytest.TempPathFactory, *, count: int) -> Path:
    """A data root of its own holding `count` fast demos and an enBIP model fitted on their
    recorded ξ (`train enbip --seg-model recorded`).

    The demos are recorded and fitted once per test process; every caller gets a copy, so what
    its tests add (scans, calibrations, baselines stored beside the model) stays its own.
    """
    if count not in _LIBRARIES:
        src = tmp_path_factory.mktemp(f"fast-library-{count}")
        record_fast_demos(src, count=count)
        assert main(["train", "enbip", "--data", str(src), "--seg-model", "recorded"]) == 0
        _LIBRARIES[count] = src
    root = tmp_path_factory.mktemp("library")
    shutil.copytree(_LIBRARIES[count], root, dirs_exist_ok=True)
    return root
