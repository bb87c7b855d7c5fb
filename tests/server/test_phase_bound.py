"""The floor under the leave-one-out phase error (`server.cli.bench.phase_bound`): an oracle
that knows each segment's duration as it begins beats a guess from time alone, and its
posterior of the demo's duration is the sonographer's own timing model."""

from __future__ import annotations

import numpy as np

from server.cli.bench.phase_bound import _posterior, demo_errors, oracle_phase_bound
from server.pipelines.demos import demo_seed
from sim.sonographer import scripted_timing


def test_once_every_duration_is_seen_only_the_hold_is_left() -> None:
    t = scripted_timing(demo_seed(0, 3))
    T, w, d_unseen, p_unseen = _posterior(t.durations, t.pauses, np.random.default_rng(0), 5000)
    assert d_unseen.shape == (5000, 0) and p_unseen.shape == (5000, 0)
    kept = T[w > 0]
    motion = t.durations.sum() + t.pauses.sum()
    assert kept.size > 1000
    assert kept.min() >= motion + 0.8 - 1e-9 and kept.max() <= motion + 1.5 + 1e-9


def test_the_oracle_beats_time_alone_and_is_exact_at_the_start() -> None:
    seeds = [demo_seed(0, i) for i in range(6)]
    bound = oracle_phase_bound(seeds, samples=4000)
    assert bound.demos == 6 and 0.0 < bound.mae < 0.05
    # time alone: t / E[T] with E[T] the mean duration, 14 s
    naive = []
    for s in seeds:
        t = scripted_timing(s)
        n = round((t.durations.sum() + t.pauses.sum() + t.hold) * 20) + 1
        j = np.arange(n)
        naive.append(np.abs(np.minimum(j / 20 / 14.0, 1.0) - j / (n - 1)).mean())
    assert bound.mae < 0.7 * float(np.mean(naive))
    e = demo_errors(seeds[0], samples=4000, rng=np.random.default_rng(1))
    assert e is not None and e[0] == 0.0 and e.max() < 0.2


def test_before_any_segment_is_read_the_posterior_is_the_sonographers_own_draws() -> None:
    T, w, d, p = _posterior(np.empty(0), np.empty(0), np.random.default_rng(2), 4000)
    assert d.shape == (4000, 4) and p.shape == (4000, 3) and np.all(w == 1.0)
    hold = T - d.sum(axis=1) - p.sum(axis=1)
    assert hold.min() >= 0.8 - 1e-9 and hold.max() <= 1.5 + 1e-9
    assert T.min() >= 10.5 and T.max() <= 17.5 and abs(float(np.mean(T)) - 14.0) < 0.2


def test_an_oracle_that_reads_each_duration_later_does_worse() -> None:
    seeds = [demo_seed(0, i) for i in range(6)]
    early, half, late = (
        oracle_phase_bound(seeds, samples=4000, reveal=r).mae for r in (0.0, 0.5, 1.0)
    )
    assert early < half < late < 0.05
