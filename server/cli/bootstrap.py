"""`liverscan bootstrap`: build whatever is missing of the embedded default library
(`server.pipelines.bootstrap`): 50 scripted demos at placement A, a segmentation dataset and
network, an enBIP model and the hand-eye calibration. One `[bootstrap]` line per part, a
progress bar within it. `make run` calls it before serving.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from tqdm import tqdm

from server.cli.common import TqdmProgress
from server.dataroot import DataRoot
from server.pipelines.bootstrap import BootstrapConfig, bootstrap

HELP = "build the missing parts of the default library: demos, segmentation and enBIP models"


def register(sub: Any, parents: list[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("bootstrap", parents=parents, help=HELP, description=HELP)
    p.add_argument("--demos", type=int, default=50, help="scripted demos at placement A (50)")
    p.add_argument("--jobs", type=int, default=2, help="demos recorded in parallel (default 2)")
    p.add_argument("--seg-frames", type=int, default=800, help="segmentation dataset frames")
    p.add_argument("--seed", type=int, default=0, help="library seed")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    p.set_defaults(func=_run)


class PartLines:
    """A `Progress` printing a `[bootstrap]` line for each part's own messages and drawing the
    messages within a part (`<part>: ...`) as a bar."""

    def __init__(self, bar: TqdmProgress) -> None:
        self._bar = bar
        self._part = ""

    def __call__(self, fraction: float, message: str) -> None:
        inner = f"{self._part}: "
        if self._part and message.startswith(inner):
            self._bar(fraction, message[len(inner) :])
        else:
            self._part = message
            tqdm.write(f"[bootstrap] {message}")
            self._bar(fraction, "")


def _run(args: argparse.Namespace) -> int:
    config = BootstrapConfig(
        demos=args.demos, jobs=args.jobs, seg_frames=args.seg_frames, seed=args.seed
    )
    with TqdmProgress("bootstrap") as bar:
        done = bootstrap(DataRoot(args.data), config, progress=PartLines(bar))
    if args.json:
        print(json.dumps(done))
    return 0
