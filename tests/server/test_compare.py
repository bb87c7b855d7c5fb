"""`liverscan evaluate compare`: every method's row from the same scans, the report folder, the
method recorded with each scan session, the pause condition, and one-line errors for bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _scan_setup import fast_library

from learner.scan import Stage, TickReport
from server.cli import main
from server.pipelines import baselines
from server.pipelines.compare import CompareConfig, HeldArm
from server.sessions.library import SessionLibrary

ROW_KEYS = {
    "runs", "successes", "plane_error_mm_mean", "plane_error_deg_mean", "force_steady_mean_n",
    "force_steady_std_n", "steps_mean", "phase_done", "plane_reached", "outcomes",
}  # fmt: skip


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return fast_library(tmp_path_factory, count=3)


def _error(capsys) -> str:
    """The error line (the progress bar, when one started, is on stderr before it)."""
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err, err
    last = err.splitlines()[-1].split("\r")[-1]
    assert last.startswith("liverscan "), err
    return last


def test_bad_input_is_one_clear_line(data, capsys) -> None:
    base = ["evaluate", "compare", "--data", str(data), "--json"]
    assert main([*base, "--methods", "enbip,lstm"]) == 2
    err = _error(capsys)
    assert "method must be one of enbip, promp, dmp, gmr, replay, got 'lstm'" in err
    assert "--methods" in err
    assert main([*base, "--runs", "0"]) == 2
    assert "runs must be at least 1, got 0 (option --runs)" in _error(capsys)
    assert main([*base, "--pause", "-1"]) == 2
    assert "--pause" in _error(capsys)
    assert main([*base, "--scale", "2"]) == 2
    assert "patient scale" in _error(capsys)
    assert main(["scan", "--data", str(data), "--method", "nope"]) == 2
    assert "(option --method)" in _error(capsys)


def test_a_method_that_cannot_fit_one_demo_says_so(data, capsys, monkeypatch) -> None:
    model = sorted((data / "models").glob("enbip-*"))[0]
    one_demo = baselines.training_states(baselines.DataRoot(data), model)[:1]
    monkeypatch.setattr(baselines, "training_states", lambda root, model_dir: one_demo)
    monkeypatch.setattr(baselines, "_cache", {})
    monkeypatch.setattr(baselines, "_states", {})
    monkeypatch.setattr(baselines, "BASELINE_FILE", "test-{method}.npz")  # no stored fit
    args = ["evaluate", "compare", "--data", str(data), "--methods", "promp", "--runs", "1"]
    assert main(args) == 2
    assert "promp needs at least 2 demos" in _error(capsys)


def test_the_held_arm_ignores_commands_for_the_pause_only() -> None:
    class Rig:
        def __init__(self) -> None:
            self.commands: list[float] = []

        def command_pose(self, T: np.ndarray) -> None:
            self.commands.append(float(T[0, 3]))

    rig = Rig()
    held = HeldArm(rig, start_step=3, ticks=4)
    obs = type("Obs", (), {"T_base_probe": np.eye(4)})()
    for k in range(10):
        T = np.eye(4)
        T[0, 3] = k
        held.command_pose(T)
        held.on_tick(obs, TickReport(tick=k, stage=Stage.S2))
    # commands 0-2 pass; after the third S2 step the arm holds command 2 for four ticks
    assert rig.commands == [0, 1, 2, 2, 2, 2, 2, 7, 8, 9]
    assert CompareConfig(pause_s=2.0, runs=1).condition == "placement A, pause 2 s"


@pytest.mark.slow
def test_compare_runs_every_method_on_the_same_scans(data, capsys) -> None:
    out_dir = data / "reports" / "cmp"
    args = ["evaluate", "compare", "--data", str(data), "--runs", "1", "--seed", "3"]
    args += ["--seg-model", "truth", "--out", str(out_dir), "--json"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out["methods"]) == list(baselines.METHODS)
    for m, row in out["methods"].items():
        assert ROW_KEYS <= set(row), m
        assert row["runs"] == 1 and row["seeds"] == [3]
        assert sum(row["outcomes"].values()) == 1
        assert row["steps_mean"] > 0  # every method reached S2 and stepped
    assert out["condition"] == "placement A"
    for name in ("report.md", "report.json", "compare.png"):
        assert (out_dir / name).is_file()
    assert "| placement A | ProMP |" in (out_dir / "report.md").read_text()
    scans = [e for e in SessionLibrary(data).list().sessions if str(e.info.kind) == "scan"]
    assert sorted(e.info.method for e in scans) == sorted(baselines.METHODS)
    # the baselines were stored beside the model and are loaded, not refitted, next time
    model = sorted((data / "models").glob("enbip-*"))[0]
    for m in baselines.METHODS[1:]:
        assert (model / f"baseline-{m}.npz").is_file()


def test_the_studio_draws_a_baselines_planned_path(data) -> None:
    from learner.baselines import BaselineImitation
    from learner.system_state import pose_from_system_state
    from server.dataroot import DataRoot
    from server.pipelines.scan_runner import load_scan_model
    from server.studio.plan import future_path

    model_dir = DataRoot(data).enbip_model()
    model, _ = load_scan_model(model_dir)
    prim = baselines.load_or_fit_baseline(DataRoot(data), model_dir, "replay")
    W = np.eye(4)
    im = BaselineImitation(model, prim, strategy="A", T_base_W=W, T_body_probe=np.eye(4))
    start = pose_from_system_state(prim.plan(None).state(0.0), W, model.q_r)
    for _ in range(20):
        im.step(np.zeros(6), start)
    path = future_path(im, n_points=11)
    assert path.phases[0] == pytest.approx(im.run.phase) and path.phases[-1] == 1.0
    want = pose_from_system_state(prim.plan(None).state(path.phases), W, model.q_r)
    np.testing.assert_allclose(path.mean_m, want[:, :3, 3], atol=1e-12)
    assert path.members_m.shape == (1, 11, 3) and np.all(path.std_m == 0)
