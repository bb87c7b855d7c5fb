"""A floor under the leave-one-out phase error of `bench enbip --accuracy --loo` (#13).

Leave-one-out compares the filter's phase with the held-out demo's normalised time t/T. The
scripted sonographer (`sim.sonographer.scripted_demo`) draws the demo's duration and each of its
segments' and pauses' durations at random, so what the probe has done so far does not fix how
much of the demo is left. This module asks how well anything could do: an *oracle* that knows,
at every instant, the exact duration of every segment and every pause that has begun (more
than the poses and images show: a filter sees a segment's duration only as it unfolds) and that
the demo has not ended yet, and that estimates t/T by its posterior median under the
sonographer's own timing model. No causal filter that sees the same demos does better on
average, so the oracle's mean absolute error is a lower bound for the benchmark's figure.

The posterior is sampled by importance sampling in the variables (d₁..d₄, s, p₁..p₃, hold),
with the weights w_j = s·d_j and total = Σd + Σp + hold; the Jacobian of that change of
variables is s³·Σd. Demos whose speed limits stretched a segment are not of the model and are
left out (none of the default library's 50 are).

Oracles that know less (`reveal`): one that learns a segment's duration only once the fraction
`reveal` of it has passed (before that: only that it has lasted so long), and a pause's only once
it has ended. `reveal = 1` is an observer that segments the motion perfectly and knows the
timing model exactly but cannot read a segment's pace before it ends; between 0 and 1, one that
reads it part-way in (a minimum-jerk segment's early motion shows its duration). A filter that
models neither the segments nor their pace has less to go on than that.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from sim.sonographer import SEGMENT_WEIGHTS, scripted_timing

TOTAL_RANGE = (10.5, 17.5)
HOLD_RANGE = (0.8, 1.5)
PAUSE_RANGE = (0.0, 0.6)
WEIGHT_RANGE = (0.7, 1.3)


@dataclass(frozen=True)
class PhaseBound:
    """The oracle's errors over a set of demos.

    Attributes:
        mae: mean over demos of each demo's mean |estimate − t/T| over its ticks.
        mae_by_decile: (10,) the same by tenth of normalised time (pooled over demos).
        demos: demos counted.
    """

    mae: float
    mae_by_decile: tuple[float, ...]
    demos: int


def _posterior(
    d_seen: np.ndarray, p_seen: np.ndarray, rng: np.random.Generator, samples: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Samples of the demo's duration T and their weights, given the durations seen so far, with
    each sample's unseen segment durations ``(samples, 4 - len(d_seen))`` and unseen pauses
    ``(samples, 3 - len(p_seen))``."""
    c = np.asarray(SEGMENT_WEIGHTS)
    i, k = len(d_seen), len(p_seen)
    lo, hi = WEIGHT_RANGE
    if i == 0:  # nothing seen yet: the sonographer's own draws
        total = rng.uniform(*TOTAL_RANGE, samples)
        hold = rng.uniform(*HOLD_RANGE, samples)
        pauses = rng.uniform(*PAUSE_RANGE, (samples, 3))
        w = rng.uniform(lo, hi, (samples, 4)) * c
        move = total - hold - pauses.sum(axis=1)
        d_all = move[:, None] * w / w.sum(axis=1, keepdims=True)
        return total, np.ones(samples), d_all, pauses[:, k:]
    s_lo = float(np.max(lo * c[:i] / d_seen))
    s_hi = float(np.min(hi * c[:i] / d_seen))
    s = rng.uniform(s_lo, s_hi, samples)
    d_unseen = rng.uniform(lo, hi, (samples, 4 - i)) * c[i:] / s[:, None]
    p_unseen = rng.uniform(*PAUSE_RANGE, (samples, 3 - k))
    d_sum = d_seen.sum() + d_unseen.sum(axis=1)
    p_sum = p_seen.sum() + p_unseen.sum(axis=1)
    T = d_sum + p_sum + rng.uniform(*HOLD_RANGE, samples)
    inside = (T >= TOTAL_RANGE[0]) & (T <= TOTAL_RANGE[1])
    # target / proposal: the seen weights' prior (s was drawn inside it), the total's prior,
    # the Jacobian s³·Σd, and 1/s for each unseen duration drawn through its weight
    return T, inside * s ** (i - 1) * d_sum, d_unseen, p_unseen


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(x)
    cum = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cum, 0.5 * cum[-1])])


def demo_errors(
    seed: int,
    *,
    rate_hz: float = 20.0,
    samples: int = 20000,
    rng: np.random.Generator,
    reveal: float = 0.0,
) -> np.ndarray | None:
    """The oracle's |estimate − t/T| at every tick of scripted demo `seed` (None when its
    speed limits stretched a segment: the timing model does not hold for it).

    Args:
        reveal: 0, the oracle knows a segment's and a pause's duration as it begins; above 0,
            a segment's once this fraction of it has passed and a pause's once it has ended
            (the module docstring).
    """
    timing = scripted_timing(seed)
    d, pauses, hold = timing.durations, timing.pauses, timing.hold
    if abs(d.sum() + pauses.sum() + hold - timing.total) > 1e-9:
        return None
    starts = np.r_[0.0, np.cumsum(d[:-1] + pauses)]
    ends = starts + d
    motion_end = ends[-1]
    n = round((motion_end + hold) * rate_hz) + 1
    cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
    errors = np.empty(n)
    for j in range(n):
        t = j / rate_hz
        begun = int(np.searchsorted(starts, t, side="right"))  # segments begun
        current = begun - 1
        if reveal <= 0.0:
            known = begun
            paused = sum(1 for q in range(3) if t >= ends[q])  # pauses begun
        else:
            read = t >= ends[current] or t - starts[current] >= reveal * d[current]
            known = begun if read else current
            paused = current  # pauses ended (pause q ends where segment q + 1 begins)
        key = (known, paused)
        if key not in cache:
            cache[key] = _posterior(d[:known], pauses[:paused], rng, samples)
        T, w, d_unseen, p_unseen = cache[key]
        if known == current:  # the current segment's duration is not read yet: it lasts longer
            w = w * (d_unseen[:, 0] > t - starts[current])
        if reveal > 0.0 and paused < 3 and ends[current] <= t < motion_end:
            w = w * (p_unseen[:, 0] > t - ends[current])  # in a pause that has not ended
        if t >= motion_end:  # holding: the demo has not ended yet
            w = w * (T >= t)
        estimate = t / _weighted_median(T, w) if w.sum() > 0 else 1.0
        errors[j] = abs(min(estimate, 1.0) - j / (n - 1))
    return errors


def oracle_phase_bound(
    seeds: Iterable[int],
    *,
    rate_hz: float = 20.0,
    samples: int = 20000,
    seed: int = 0,
    reveal: float = 0.0,
) -> PhaseBound:
    """The oracle's leave-one-out phase error over the scripted demos of these seeds
    (`reveal`: see :func:`demo_errors`)."""
    rng = np.random.default_rng(seed)
    per_demo: list[float] = []
    by = np.zeros(10)
    count = np.zeros(10)
    for s in seeds:
        e = demo_errors(int(s), rate_hz=rate_hz, samples=samples, rng=rng, reveal=reveal)
        if e is None:
            continue
        per_demo.append(float(e.mean()))
        decile = np.minimum((np.arange(len(e)) / (len(e) - 1) * 10).astype(int), 9)
        np.add.at(by, decile, e)
        np.add.at(count, decile, 1)
    if not per_demo:
        return PhaseBound(float("nan"), tuple([float("nan")] * 10), 0)
    return PhaseBound(
        mae=float(np.mean(per_demo)),
        mae_by_decile=tuple(float(v) for v in by / np.maximum(count, 1)),
        demos=len(per_demo),
    )
