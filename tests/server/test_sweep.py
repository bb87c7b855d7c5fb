"""`liverscan evaluate sweep`: the grid and its seeds, bad input, the report, and the real thing
on the simulator: serial and local-Ray sweeps give identical cells, a re-run skips finished
runs, and injected crashes (a raising run, a dying Ray worker) are reported and retried while
the other runs finish."""

from __future__ import annotations

import json
import socket
import time

import pytest
from _scan_setup import fast_library

from server.cli import main
from server.errors import BadArgument, Unavailable
from server.pipelines.sweep import SweepConfig, placement_of, run_sweep
from server.pipelines.sweep_figures import write_heatmaps
from server.pipelines.sweep_runs import FAILED_DIR, RUNS_DIR, Fault, run_seed
from sim.phantom import PLACEMENTS, parse_placement

CELL_KEYS = {
    "method", "dx_mm", "dy_mm", "yaw_deg", "runs", "successes", "plane_error_mm_mean",
    "force_steady_mean_n", "failed", "retried", "errors",
}  # fmt: skip


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return fast_library(tmp_path_factory, count=8)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])  # closed again when the block ends


def test_a_runs_seed_depends_only_on_its_cell_and_index() -> None:
    small = SweepConfig(offsets_mm=(0.0,), yaw_deg=(0.0,), runs=2)
    big = SweepConfig(offsets_mm=(-30.0, 0.0, 30.0), yaw_deg=(-12.0, 0.0, 12.0), runs=3)
    seeds_small = {s.run_id: s.seed for s in small.specs("m", "truth")}
    seeds_big = {s.run_id: s.seed for s in big.specs("m", "truth")}
    assert all(seeds_big[k] == v for k, v in seeds_small.items())
    assert len(set(seeds_big.values())) == len(seeds_big) == 3 * 3 * 3 * 3
    assert seeds_small["enbip_dx+0_dy+0_yaw+0_r1"] == run_seed(0, 0.0, 0.0, 0.0, 1)
    assert run_seed(1, 0.0, 0.0, 0.0, 1) != run_seed(0, 0.0, 0.0, 0.0, 1)
    # the cell (0, 0, 0) is placement A itself; offsets move its origin in the base frame
    a = PLACEMENTS["A"]
    p = parse_placement(placement_of(0.0, 0.0, 0.0))
    assert (p.x_m, p.y_m, p.yaw_deg) == (a.x_m, a.y_m, a.yaw_deg)
    q = parse_placement(placement_of(-60.0, 30.0, 12.0))
    assert (q.x_m, q.y_m, q.yaw_deg) == pytest.approx((a.x_m - 0.06, a.y_m + 0.03, 12.0))


def test_bad_sweep_options_say_what_to_change(tmp_path, capsys) -> None:
    with pytest.raises(BadArgument, match="offsets must list at least one value"):
        SweepConfig(offsets_mm=())
    with pytest.raises(BadArgument, match="yaw angles must list at least one value"):
        SweepConfig(offsets_mm=(0.0,), yaw_deg=())
    with pytest.raises(BadArgument, match="methods must list at least one of enbip"):
        SweepConfig(offsets_mm=(0.0,), methods=(" ",))
    with pytest.raises(BadArgument, match=r"unknown method 'dmpp': known methods are enbip"):
        SweepConfig(offsets_mm=(0.0,), methods=("dmpp",))
    with pytest.raises(BadArgument, match="runs must lie in"):
        SweepConfig(offsets_mm=(0.0,), runs=0)
    with pytest.raises(BadArgument, match="off the bed"):
        SweepConfig(offsets_mm=(0.0, 900.0))
    with pytest.raises(BadArgument, match="strategy must be one of"):
        SweepConfig(offsets_mm=(0.0,), strategy="E")
    base = ["evaluate", "sweep", "--data", str(tmp_path), "--json"]
    cases = [
        (["--offsets-mm", ""], "(option --offsets-mm)"),
        (["--offsets-mm", "0", "--yaw-deg", ","], "option --yaw-deg"),
        (["--offsets-mm", "a,b"], "offsets must be comma-separated numbers"),
        (
            ["--offsets-mm", "0", "--methods", "nope"],
            "known methods are enbip, promp, dmp, gmr, replay (option --methods)",
        ),
        (["--offsets-mm", "0", "--ray", "nowhere"], "is not host:port"),
    ]
    for extra, message in cases:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err


def test_an_unreachable_ray_address_is_an_error_within_seconds(tmp_path, capsys) -> None:
    address = f"127.0.0.1:{_closed_port()}"
    t0 = time.perf_counter()
    with pytest.raises(Unavailable, match=f"no Ray cluster answers at {address}.*ray start"):
        run_sweep(tmp_path, SweepConfig(offsets_mm=(0.0,), ray=address))
    args = ["evaluate", "sweep", "--data", str(tmp_path), "--offsets-mm", "0", "--ray", address]
    assert main(args) == 2
    assert "no Ray cluster answers" in capsys.readouterr().err
    seg = ["evaluate", "seg", "--data", str(tmp_path), "--ray", address]
    assert main(seg) == 2
    assert "no Ray cluster answers" in capsys.readouterr().err
    assert time.perf_counter() - t0 < 20.0  # the "within seconds", generously


def test_heatmaps_and_the_report_are_written_per_method(tmp_path) -> None:
    offsets, yaws = [-60.0, 0.0, 60.0], [-12.0, 12.0]
    cells = [
        {
            "method": m, "dx_mm": dx, "dy_mm": dy, "yaw_deg": yaw, "runs": 2,
            "successes": 2 if dx == 0 else 0, "success_rate": 1.0 if dx == 0 else 0.0,
            "failed": 1 if dx > 0 else 0, "plane_error_mm_mean": None if dx > 0 else abs(dx),
        }
        for m in ("enbip", "other") for yaw in yaws for dy in offsets for dx in offsets
    ]  # fmt: skip
    result = {"offsets_mm": offsets, "yaw_deg": yaws, "methods": ["enbip", "other"],
              "cells": cells, "runs": 2}  # fmt: skip
    paths = write_heatmaps(tmp_path, result)
    assert [p.name for p in paths] == ["sweep_enbip.png", "sweep_other.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)


def test_a_run_that_crashes_twice_is_reported_in_its_cell(data, tmp_path) -> None:
    spec_id = "enbip_dx+0_dy+0_yaw+0_r0"
    config = SweepConfig(
        offsets_mm=(0.0,), runs=1, seg_model="truth", out=tmp_path, faults=(Fault((spec_id,)),)
    )
    result = run_sweep(data, config)
    (cell,) = result["cells"]
    assert cell["runs"] == 0 and cell["failed"] == 1 and cell["successes"] == 0
    assert len(cell["errors"]) == 2 and "InjectedFault: injected fault" in cell["errors"][0]
    assert result["failed"] == 1 and result["finished"] == 0
    failed = json.loads((tmp_path / FAILED_DIR / f"{spec_id}.json").read_text())
    assert failed["status"] == "failed" and failed["attempts"] == 2
    assert not (tmp_path / RUNS_DIR / f"{spec_id}.json").exists()  # tried again next time
    assert (tmp_path / "sweep.json").is_file() and (tmp_path / "sweep_enbip.png").is_file()


def _cells(result: dict) -> list[dict]:
    return result["cells"]


@pytest.mark.slow
def test_serial_and_local_ray_sweeps_agree_resume_and_survive_crashes(data, tmp_path) -> None:
    grid = {"offsets_mm": (0.0,), "yaw_deg": (0.0, 12.0), "seg_model": "truth"}
    seen: list[float] = []
    serial = run_sweep(
        data,
        SweepConfig(**grid, runs=1, out=tmp_path / "serial"),
        progress=lambda f, m: seen.append(f),
    )
    assert seen == [0.5, 1.0] and serial["ran"] == 2 and serial["executor"] == "serial"
    assert all(CELL_KEYS <= set(c) for c in serial["cells"])
    assert [c["runs"] for c in serial["cells"]] == [1, 1]
    assert sum(c["successes"] for c in serial["cells"]) >= 1  # A and A turned 12° are easy

    ray = run_sweep(data, SweepConfig(**grid, runs=1, out=tmp_path / "ray", ray="local"))
    assert ray["executor"] == "local Ray" and ray["ran"] == 2
    assert _cells(ray) == _cells(serial)  # same seeds, same scans, whatever ran them

    # the same command again: nothing is scanned, the cells are read back
    again = run_sweep(data, SweepConfig(**grid, runs=1, out=tmp_path / "ray"))
    assert again["ran"] == 0 and again["skipped"] == 2 and _cells(again) == _cells(serial)

    # one more run per cell on Ray: one run's worker dies on both attempts, the other's
    # first attempt raises; the first is reported failed, the second retried, nothing lost
    dying, flaky = "enbip_dx+0_dy+0_yaw+0_r1", "enbip_dx+0_dy+0_yaw+12_r1"
    faults = (Fault((dying,), attempts=2, kind="exit"), Fault((flaky,), attempts=1))
    more = run_sweep(
        data, SweepConfig(**grid, runs=2, out=tmp_path / "ray", ray="local", faults=faults)
    )
    assert more["skipped"] == 2 and more["ran"] == 2
    c0, c12 = more["cells"]
    assert c0["runs"] == 1 and c0["failed"] == 1 and len(c0["errors"]) == 2, c0
    assert c12["runs"] == 2 and c12["failed"] == 0 and c12["retried"] == 1, c12
    assert "InjectedFault" in c12["errors"][0]
    assert (tmp_path / "ray" / FAILED_DIR / f"{dying}.json").is_file()
    assert (tmp_path / "ray" / RUNS_DIR / f"{flaky}.json").is_file()
