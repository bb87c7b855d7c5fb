"""Synthetic, correlated demonstrations with a known phase, for tests and benchmarks.

Every trajectory is ``y(φ) = m(φ) + Σ_k s_k g_k(φ) + ε``: a smooth template m (D dimensions), a
per-demo style vector ``s ~ N(0, I_K)`` that moves all dimensions together through smooth shapes
g_k (so unobserved dimensions are predictable from observed ones), and white noise ε. A demo of T
steps is sampled at ``φ_t = t/(T-1)``, so its true phase is known.

:meth:`SyntheticTask.warped_demo` samples the same trajectory at a warped progress
``u = g(τ)``, ``τ = t/(T-1)``: a smooth monotone time warp (the demonstrator is faster in some
parts, slower in others) and optionally a hold at the end (the slow final approach of the scan
demos). Its true phase is still its normalised time τ, the phase the model is fitted with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SyntheticTask:
    """A random smooth task in D dimensions with K correlated style factors.

    Build it with :meth:`create`; draw demos with :meth:`demo`.
    """

    freqs: FloatArray  # (D, 3) template frequencies
    phases: FloatArray  # (D, 3) template phase offsets
    amps: FloatArray  # (D, 3) template amplitudes
    style_freqs: FloatArray  # (K, D) style-shape frequencies
    style_phases: FloatArray  # (K, D)
    style_amp: float
    noise: float

    @classmethod
    def create(
        cls,
        rng: np.random.Generator,
        n_dims: int = 12,
        *,
        n_styles: int = 3,
        style_amp: float = 0.15,
        noise: float = 0.01,
    ) -> SyntheticTask:
        """A task with random smooth template and style shapes (frequencies ≤ 1.5 per phase)."""
        return cls(
            freqs=rng.uniform(0.3, 1.5, (n_dims, 3)),
            phases=rng.uniform(0, 2 * np.pi, (n_dims, 3)),
            amps=rng.uniform(0.2, 1.0, (n_dims, 3)) / np.arange(1, 4),
            style_freqs=rng.uniform(0.2, 1.0, (n_styles, n_dims)),
            style_phases=rng.uniform(0, 2 * np.pi, (n_styles, n_dims)),
            style_amp=style_amp,
            noise=noise,
        )

    @property
    def n_dims(self) -> int:
        """D."""
        return int(self.freqs.shape[0])

    def mean(self, phase: FloatArray) -> FloatArray:
        """The template m(φ): phases ``(T,)`` -> ``(T, D)``."""
        ph = np.asarray(phase, dtype=float)[:, None, None]
        return (self.amps * np.sin(2 * np.pi * self.freqs * ph + self.phases)).sum(axis=-1)

    def clean(self, phase: FloatArray, style: FloatArray) -> FloatArray:
        """Noise-free trajectory ``m(φ) + Σ_k s_k g_k(φ)``: ``(T,)``, ``(K,)`` -> ``(T, D)``."""
        ph = np.asarray(phase, dtype=float)[:, None, None]
        shapes = np.sin(2 * np.pi * self.style_freqs * ph + self.style_phases)  # (T, K, D)
        return self.mean(phase) + self.style_amp * np.einsum("k,tkd->td", style, shapes)

    def demo(
        self, rng: np.random.Generator, n_steps: int, style: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """One noisy demo of ``n_steps`` steps and its true phase: ``(T, D)``, ``(T,)``."""
        s = np.asarray(rng.standard_normal(self.style_freqs.shape[0]) if style is None else style)
        phase = np.linspace(0.0, 1.0, n_steps)
        y = self.clean(phase, s) + self.noise * rng.standard_normal((n_steps, self.n_dims))
        return y, phase

    def demos(
        self, rng: np.random.Generator, n_demos: int, min_steps: int, max_steps: int
    ) -> list[FloatArray]:
        """``n_demos`` demos with lengths uniform in ``[min_steps, max_steps]``."""
        lengths = rng.integers(min_steps, max_steps + 1, n_demos)
        return [self.demo(rng, int(T))[0] for T in lengths]

    def warped_demo(
        self,
        rng: np.random.Generator,
        n_steps: int,
        *,
        warp: float = 0.3,
        hold: float = 0.0,
        style: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """One noisy demo at a warped progress, and its true phase τ: ``(T, D)``, ``(T,)``.

        Args:
            rng: random generator (style, warp and noise).
            n_steps: T.
            warp: amplitude of the warp ``g(τ) = τ + Σ_k a_k sin(kπτ)/(kπ)``, k = 1, 2, with
                ``a_k ~ U(-warp, warp)``; ``g' ≥ 1 - 2·warp``, so any warp < 0.5 is monotone.
            hold: fraction of the demo spent holding the final state (the motion itself is
                compressed into the first ``1 - hold`` of the time).
            style: the style vector s (default: drawn).
        """
        s = np.asarray(rng.standard_normal(self.style_freqs.shape[0]) if style is None else style)
        a = rng.uniform(-warp, warp, 2)
        tau = np.linspace(0.0, 1.0, n_steps)
        v = np.minimum(tau / (1.0 - hold), 1.0) if hold > 0 else tau
        u = v + sum(a[k] * np.sin((k + 1) * np.pi * v) / ((k + 1) * np.pi) for k in range(2))
        y = self.clean(u, s) + self.noise * rng.standard_normal((n_steps, self.n_dims))
        return y, tau

    def warped_demos(
        self,
        rng: np.random.Generator,
        n_demos: int,
        min_steps: int,
        max_steps: int,
        *,
        warp: float = 0.3,
        hold: float = 0.0,
    ) -> list[FloatArray]:
        """``n_demos`` warped demos (:meth:`warped_demo`), lengths uniform in the range."""
        lengths = rng.integers(min_steps, max_steps + 1, n_demos)
        return [self.warped_demo(rng, int(T), warp=warp, hold=hold)[0] for T in lengths]
