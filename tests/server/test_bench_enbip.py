"""`liverscan bench enbip --accuracy`: the ablation's keys, and a data root without demos."""

import json

from server.cli import main


def test_bench_enbip_accuracy_reports_every_filter(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    args = ["bench", "enbip", "--accuracy", "--problems", "1", "--filter-seeds", "1", "--json"]
    assert main([*args, "--data", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    for name in (
        "paper",
        "robust",
        "robust_stochastic",
        "robust_scan",
        "robust_prior",
        "robust_reverting",
    ):
        assert 0.0 < out[f"synthetic_{name}_phase_mae"] < 0.1
        assert out[f"synthetic_{name}_runs"] == 8
    assert out["synthetic_robust_phase_mae"] < out["synthetic_paper_phase_mae"]
    assert main([*args, "--data", str(tmp_path), "--loo"]) == 2
    assert "leave-one-out needs at least 3 good demo sessions" in capsys.readouterr().err
