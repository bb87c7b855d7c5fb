"""`liverscan train seg|enbip`: fit a segmentation network or an enBIP model."""

from __future__ import annotations

import argparse
from types import ModuleType
from typing import Any

from server.cli import train_enbip, train_seg
from server.cli.groups import register_group

TRAINERS: dict[str, tuple[ModuleType, str]] = {
    "seg": (train_seg, train_seg.HELP),
    "enbip": (train_enbip, train_enbip.HELP),
}


def register(sub: Any, parents: list[argparse.ArgumentParser]) -> None:
    register_group(
        sub,
        parents,
        name="train",
        help_text="train a model; writes a versioned model under <data>/models/",
        entries=TRAINERS,
    )
