"""`liverscan train seg|enbip`: fit a segmentation network or an enBIP model."""

from __future__ import annotations

import argparse
from typing import Any

from server.cli_groups import register_group

TRAINERS: dict[str, str] = {
    "seg": "train a liver segmentation network on simulated frames",
    "enbip": "fit an enBIP model from demo sessions",
}


def register(sub: Any, parents: list[argparse.ArgumentParser]) -> None:
    register_group(
        sub,
        parents,
        name="train",
        prefix="train",
        help_text="train a model; writes a versioned model under <data>/models/",
        entries=TRAINERS,
    )
