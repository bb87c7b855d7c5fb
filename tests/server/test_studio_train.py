"""A segmentation training job through the REST API: progress at least once per epoch with the
epoch and validation Dice, and Cancel ends it within seconds without leaving a model behind."""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from typing import Any

import pytest
import torch
from fastapi.testclient import TestClient

from server.cli import main
from server.dataroot import DataRoot
from server.studio import Studio, StudioConfig, models
from server.studio.api import create_app

EPOCH_DONE = re.compile(r"epoch (\d+)/20: val Dice [01]\.\d{3}")


@pytest.fixture(scope="module")
def studio(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Studio]:
    data = tmp_path_factory.mktemp("data")
    assert main(["seg-dataset", "--data", str(data), "--frames", "32", "--quiet"]) == 0
    s = Studio(StudioConfig(data_root=data, rig="fake"))
    s.start()
    threads = torch.get_num_threads()
    yield s
    s.close()
    torch.set_num_threads(threads)  # training sets the process-wide count


@pytest.fixture(scope="module")
def client(studio: Studio) -> TestClient:
    return TestClient(create_app(studio, viser_url="http://127.0.0.1:8080"))


def _poll(client: TestClient, job_id: str, until: Any, timeout_s: float) -> list[dict[str, Any]]:
    """Job views every 50 ms until `until(view)` holds (or the time is up)."""
    seen: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        view = client.get(f"/api/jobs/{job_id}").json()
        view["t_s"] = time.monotonic()
        seen.append(view)
        if until(view):
            break
        time.sleep(0.05)
    return seen


@pytest.mark.slow
def test_seg_training_job_reports_each_epoch_and_cancels(
    client: TestClient, studio: Studio, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(models, "SEG_TRAIN_THREADS", 1)
    r = client.post("/api/models/train", json={"kind": "seg", "epochs": 20})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]

    def two_epochs_done(view: dict[str, Any]) -> bool:
        m = EPOCH_DONE.search(view["message"])
        return view["state"] != "running" or (m is not None and int(m.group(1)) >= 2)

    seen = _poll(client, job_id, two_epochs_done, timeout_s=300)
    assert seen[-1]["state"] == "running", seen[-1]
    progress = [v["progress"] for v in seen]
    assert len(set(progress)) >= 3 and progress == sorted(progress) and progress[-1] < 0.5
    epochs = {int(m.group(1)) for v in seen if (m := EPOCH_DONE.search(v["message"]))}
    assert epochs == {1, 2}  # each shows until the next batch ends: seen at a 50 ms poll
    assert any(re.fullmatch(r"epoch 2/20: batch \d+/\d+", v["message"]) for v in seen)

    t_cancel = time.monotonic()
    assert client.post(f"/api/jobs/{job_id}/cancel").status_code == 200
    ended = _poll(client, job_id, lambda v: v["state"] != "running", timeout_s=20)
    assert ended[-1]["state"] == "cancelled", ended[-1]
    assert ended[-1]["t_s"] - t_cancel < 20
    root = DataRoot(studio.data_root)
    assert sorted(p.name for p in root.models.iterdir()) == []  # no model, nothing aside
    assert client.get("/api/models").json() == {"models": []}
    # what the lead's note quotes: (time, progress, message) at each change, and the seconds
    # from cancel to cancelled (shown with -s)
    t0, last = seen[0]["t_s"], None
    print("\nseg training job through the API: (t_s, progress, message)")
    for v in seen + ended:
        if (v["progress"], v["message"], v["state"]) != last:
            last = (v["progress"], v["message"], v["state"])
            print(f"  ({v['t_s'] - t0:.2f}, {v['progress']}, {v['message']!r}) {v['state']}")
    print(f"cancel -> cancelled: {ended[-1]['t_s'] - t_cancel:.2f} s")


@pytest.mark.parametrize("n_basis", [1, 61])
def test_enbip_basis_count_is_checked_by_the_training_config(client: TestClient, n_basis: int):
    r = client.post("/api/models/train", json={"kind": "enbip", "n_basis": n_basis})
    assert r.status_code == 400
    assert r.json()["detail"].startswith("the number of basis functions must be a whole number")
    assert all(j["kind"] != "enbip" for j in client.get("/api/jobs").json()["jobs"])
