"""The data root: the one owner of the data folder's layout and of model resolution.

```
<root>/sessions/            MCAP sessions (+ .json sidecars, .mcap.part while recording)
<root>/trash/               sessions moved aside, restorable
<root>/models/enbip-*/      enBIP models (model.npz, meta.json)
<root>/models/seg-*/        segmentation networks (model.json, weights)
<root>/datasets/seg/NAME/   segmentation datasets
<root>/calibration/         the hand-eye calibration (hand_eye.json)
<root>/scans/               the studio's scan reports
<root>/reports/             evaluation reports (tables, figures)
```

Nothing else joins these paths. Reading is free of side effects: no method creates a folder or
moves a file unless its name says so (`ensure`, `new_model_dir`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from server.errors import NotFound

ENBIP_PREFIX = "enbip-"
ENBIP_FILE = "model.npz"
ENBIP_META = "meta.json"
SEG_PREFIX = "seg-"
SEG_META = "model.json"  # learner.seg.infer.MODEL_JSON
CALIBRATION_FILE = "hand_eye.json"
LATEST = "latest"


@dataclass(frozen=True)
class DataRoot:
    """The layout of one data folder (default `recordings/`)."""

    path: Path

    def __init__(self, path: str | Path) -> None:
        object.__setattr__(self, "path", Path(path))

    # ---- folders ---------------------------------------------------------------------------

    @property
    def sessions(self) -> Path:
        return self.path / "sessions"

    @property
    def trash(self) -> Path:
        return self.path / "trash"

    @property
    def models(self) -> Path:
        return self.path / "models"

    @property
    def datasets(self) -> Path:
        return self.path / "datasets"

    @property
    def scans(self) -> Path:
        return self.path / "scans"

    @property
    def reports(self) -> Path:
        return self.path / "reports"

    @property
    def calibration(self) -> Path:
        """The hand-eye calibration file (may not exist yet)."""
        return self.path / "calibration" / CALIBRATION_FILE

    def seg_dataset(self, name: str) -> Path:
        """The folder of segmentation dataset `name` (a name, or a folder given as a path)."""
        given = Path(name)
        return given if given.is_dir() else self.datasets / "seg" / name

    def report(self, name: str) -> Path:
        """The folder of report `name` under reports/ (not created)."""
        return self.reports / name

    def ensure(self) -> DataRoot:
        """Create the top-level folders the studio writes into."""
        for folder in (self.sessions, self.models, self.scans, self.reports):
            folder.mkdir(parents=True, exist_ok=True)
        return self

    # ---- models ------------------------------------------------------------------------------

    def enbip_models(self) -> list[Path]:
        """Trained enBIP model folders, oldest first."""
        if not self.models.is_dir():
            return []
        found = [p for p in self.models.glob(f"{ENBIP_PREFIX}*") if (p / ENBIP_FILE).is_file()]
        return sorted(found, key=lambda p: p.name)

    def seg_models(self, arch: str | None = None) -> list[Path]:
        """Trained segmentation model folders (of `arch` if given), oldest first."""
        if not self.models.is_dir():
            return []
        prefix = f"{SEG_PREFIX}{arch}-" if arch else SEG_PREFIX
        found = [p for p in self.models.glob(f"{prefix}*") if (p / SEG_META).is_file()]
        return sorted(found, key=lambda p: ((p / SEG_META).stat().st_mtime, p.name))

    def enbip_model(self, ident: str = LATEST) -> Path:
        """The folder of enBIP model `ident`: an id, a folder, or `latest` (the newest).

        Raises:
            NotFound: no such model (the message lists the known ones).
        """
        if ident in ("", LATEST):
            found = self.enbip_models()
            if not found:
                raise NotFound(
                    f"no enBIP model under {self.models}: train one from demo sessions first "
                    "(`liverscan train enbip`, the studio's Train tab, or `liverscan bootstrap`)"
                )
            return found[-1]
        for cand in (Path(ident), self.models / ident):
            if (cand / ENBIP_FILE).is_file():
                return cand
        known = ", ".join(p.name for p in self.enbip_models()) or "none"
        raise NotFound(f"no enBIP model {ident!r} (known: {known})")

    def seg_model(self, ident: str | None = LATEST, *, arch: str | None = None) -> Path:
        """The folder of segmentation model `ident`: an id, a folder, or `latest`/None.

        Raises:
            NotFound: no such model (the message lists the known ones).
        """
        if ident in (None, "", LATEST):
            found = self.seg_models(arch)
            if not found:
                kind = f" ({arch})" if arch else ""
                raise NotFound(
                    f"no segmentation model{kind} under {self.models}: train one first "
                    "(`liverscan train seg`, the studio's Train tab, or `liverscan bootstrap`)"
                )
            return found[-1]
        for cand in (Path(str(ident)), self.models / str(ident)):
            if (cand / SEG_META).is_file():
                return cand
        known = ", ".join(p.name for p in self.seg_models()) or "none"
        raise NotFound(f"no segmentation model {ident!r} (known: {known})")

    def new_model_dir(self, prefix: str) -> Path:
        """A fresh, unused model id folder path `<prefix><YYYYmmdd-HHMMSS>[-k]` (not created)."""
        stamp = time.strftime("%Y%m%d-%H%M%S")
        cand = self.models / f"{prefix}{stamp}"
        k = 1
        while cand.exists() or cand.with_name(cand.name + ".part").exists():
            k += 1
            cand = self.models / f"{prefix}{stamp}-{k}"
        return cand
