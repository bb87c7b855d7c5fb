"""`liverscan train seg|enbip`: fit a segmentation network or an enBIP model."""

from __future__ import annotations

import argparse
from types import ModuleType
from typing import Any

from server.cli.groups import register_group
from server.pipelines import train_enbip, train_seg

TRAINERS: dict[str, tuple[ModuleType, str]] = {
    "seg": (train_seg, "train a liver segmentation network on simulated frames"),
    "enbip": (train_enbip, "fit an enBIP model from demo sessions"),
}


def register(sub: Any, parents: list[argparse.ArgumentParser]) -> None:
    register_group(
        sub,
        parents,
        name="train",
        help_text="train a model; writes a versioned model under <data>/models/",
        entries=TRAINERS,
    )
