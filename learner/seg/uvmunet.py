"""UltraLight VM-UNet (the paper's UVM-UNet, ref. [16]) in plain PyTorch for the CPU.

Written after Wu et al., "UltraLight VM-UNet: Parallel Vision Mamba significantly reduces
parameters for skin lesion segmentation" (Patterns 2025; public code under the MIT licence),
with the Mamba block re-implemented here (no CUDA extension) on top of `learner.seg.scan`.
The paper (Sec. 2.1, 3.2) segments the liver with it to build the image state ξ.

Layout (channels c = (8, 16, 24, 32, 48, 64), input 256×256):
    encoder 1–3  conv 3×3 → GroupNorm → max-pool → GELU          (128², 64², 32²)
    encoder 4–5  PVM      → GroupNorm → max-pool → GELU          (16², 8²)
    encoder 6    PVM → GELU                                       (8²)
    bridge       spatial then channel attention on the five skips (SC_Att_Bridge)
    decoder 1–3  PVM → GroupNorm (→ bilinear ×2) → GELU, + skip
    decoder 4–5  conv 3×3 → GroupNorm → bilinear ×2 → GELU, + skip
    final        1×1 conv → bilinear ×2 → one logit per pixel

Differences from the reference code, on purpose: one input channel (B-mode is grey), the
network returns logits (the sigmoid is applied by the loss and by inference), and the Mamba
blocks keep Mamba's own initialisation of Δ (the reference overwrote it with its Linear init).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit, prange
from torch import nn

from learner.seg.scan import _FAST, _exp, run_parallel, selective_scan

__all__ = ["MambaBlock", "PVMLayer", "UltraLightVMUNet"]

ScanFn = Callable[..., torch.Tensor]


class MambaBlock(nn.Module):
    """A Mamba block (Gu & Dao 2023) with the selective scan of `learner.seg.scan`.

    Args:
        d_model: Token width.
        d_state: SSM state size n.
        d_conv: Causal depthwise convolution width.
        expand: d_inner = expand · d_model.
        scan: The selective-scan function (the fast kernel by default).
    """

    def __init__(
        self,
        d_model: int,
        *,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 2,
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        scan: ScanFn = selective_scan,
    ) -> None:
        super().__init__()
        self.d_inner = expand * d_model
        self.d_state = d_state
        self.dt_rank = math.ceil(d_model / 16)
        self.scan = scan
        self.in_proj = nn.Linear(d_model, 2 * self.d_inner, bias=False)
        self.conv1d = nn.Conv1d(
            self.d_inner, self.d_inner, d_conv, groups=self.d_inner, padding=d_conv - 1
        )
        self.x_proj = nn.Linear(self.d_inner, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, self.d_inner, bias=True)
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=False)
        # Mamba's initialisation: softplus(bias) log-uniform in [dt_min, dt_max]; S4D-real A.
        std = self.dt_rank**-0.5
        nn.init.uniform_(self.dt_proj.weight, -std, std)
        with torch.no_grad():
            u = torch.rand(self.d_inner, generator=torch.Generator().manual_seed(0))
            dt = torch.exp(u * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
            dt = dt.clamp(min=1e-4)
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        A = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(self.d_inner, 1)
        self.A_log = nn.Parameter(torch.log(A))
        self.D = nn.Parameter(torch.ones(self.d_inner))

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        """(b, L, d_model) → (b, L, d_model)."""
        L = hidden.shape[1]
        if not torch.is_grad_enabled() and hidden.device.type == "cpu":
            # token-major, with the causal conv + silu compiled: no layout copies
            xz_t = self.in_proj(hidden)  # (b, L, 2·d_inner)
            x_t = _causal_conv_silu(xz_t, self.conv1d)  # (b, L, d_inner)
            x_dbl = self.x_proj(x_t)  # (b, L, r + 2n)
            x, z = x_t.transpose(1, 2), xz_t[..., self.d_inner :].transpose(1, 2)
        else:
            xz = self.in_proj(hidden).transpose(1, 2)  # (b, 2·d_inner, L)
            x, z = xz.chunk(2, dim=1)
            x = F.silu(self.conv1d(x)[..., :L])
            x_dbl = self.x_proj(x.transpose(1, 2))  # (b, L, r + 2n)
        dt, B, C = torch.split(x_dbl, [self.dt_rank, self.d_state, self.d_state], dim=-1)
        dt = (dt @ self.dt_proj.weight.T).transpose(1, 2)  # (b, d_inner, L)
        y = self.scan(
            x,
            dt,
            -torch.exp(self.A_log),
            B.transpose(1, 2),
            C.transpose(1, 2),
            self.D,
            z,
            delta_bias=self.dt_proj.bias,
            delta_softplus=True,
        )
        return self.out_proj(y.transpose(1, 2))


def _causal_conv_silu(xz: torch.Tensor, conv: nn.Conv1d) -> torch.Tensor:
    """silu(conv(x)[..., :L]) of the first d_inner channels of token-major (b, L, 2·d_inner)."""
    d = conv.out_channels
    w = conv.weight.detach()[:, 0].to(torch.float32).contiguous().numpy()  # (d, k)
    bias = (
        conv.bias.detach().to(torch.float32).numpy()
        if conv.bias is not None
        else np.zeros(d, np.float32)
    )
    src = xz.detach().to(torch.float32).contiguous().numpy()
    out = np.empty((xz.shape[0], xz.shape[1], d), np.float32)
    run_parallel(_causal_conv_silu_kernel, src, w, bias, out)
    return torch.from_numpy(out).to(xz.dtype)


@njit(parallel=True, fastmath=_FAST, cache=True)
def _causal_conv_silu_kernel(
    xz: np.ndarray, w: np.ndarray, bias: np.ndarray, out: np.ndarray
) -> None:
    # out[i, t, j] = silu(bias_j + Σ_q w[j, q] x[i, t - (k - 1) + q, j]): Conv1d with padding
    # k - 1, first L outputs (causal); x = xz[..., :d]. Vectorised over the channels j.
    b, L, d = out.shape
    k = w.shape[1]
    for i in prange(b):
        acc = np.empty(d, np.float32)
        for t in range(L):
            acc[:] = bias
            for q in range(k):
                s = t - (k - 1) + q
                if s >= 0:
                    for j in range(d):
                        acc[j] += w[j, q] * xz[i, s, j]
            for j in range(d):
                out[i, t, j] = acc[j] / (np.float32(1.0) + _exp(-acc[j]))


class PVMLayer(nn.Module):
    """Parallel vision Mamba layer: four channel chunks through one shared Mamba block.

    LayerNorm → split channels in 4 → Mamba(chunk) + skip_scale · chunk → concat → LayerNorm →
    Linear projection. The four chunks are stacked along the batch axis so the shared block
    runs once, which is the same computation as four calls.
    """

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        *,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 2,
        scan: ScanFn = selective_scan,
    ) -> None:
        super().__init__()
        self.input_dim = input_dim
        self.output_dim = output_dim
        self.norm = nn.LayerNorm(input_dim)
        self.mamba = MambaBlock(
            input_dim // 4, d_state=d_state, d_conv=d_conv, expand=expand, scan=scan
        )
        self.proj = nn.Linear(input_dim, output_dim)
        self.skip_scale = nn.Parameter(torch.ones(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(b, C_in, H, W) → (b, C_out, H, W)."""
        b, c, h, w = x.shape
        # permute-then-reshape is free for channels-last input (how inference runs it)
        tokens = self.norm(x.permute(0, 2, 3, 1).reshape(b, h * w, c))  # (b, L, C)
        chunks = torch.cat(tokens.chunk(4, dim=2), dim=0)  # (4b, L, C/4)
        mixed = self.mamba(chunks) + self.skip_scale * chunks
        mixed = torch.cat(mixed.chunk(4, dim=0), dim=2)  # (b, L, C)
        out = self.proj(self.norm(mixed))
        return out.reshape(b, h, w, self.output_dim).permute(0, 3, 1, 2)


class _ChannelAttBridge(nn.Module):
    def __init__(self, c_list: tuple[int, ...]) -> None:
        super().__init__()
        total = sum(c_list) - c_list[-1]
        self.get_all_att = nn.Conv1d(1, 1, kernel_size=3, padding=1, bias=False)
        self.att = nn.ModuleList(nn.Linear(total, c) for c in c_list[:5])

    def forward(self, ts: list[torch.Tensor]) -> list[torch.Tensor]:
        if ts[0].shape[0] > 1 and not torch.is_grad_enabled():
            # one sample at a time, as in `_norm`: the batched conv1d and matmul round differently
            each = [self([t[i : i + 1] for t in ts]) for i in range(ts[0].shape[0])]
            return [torch.cat(parts) for parts in zip(*each, strict=True)]
        pooled = torch.cat([t.mean(dim=(2, 3)) for t in ts], dim=1)  # (b, Σc)
        att = self.get_all_att(pooled.unsqueeze(1))  # (b, 1, Σc)
        return [torch.sigmoid(lin(att)).transpose(1, 2).unsqueeze(-1) for lin in self.att]


class _SpatialAttBridge(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.shared_conv2d = nn.Conv2d(2, 1, 7, stride=1, padding=9, dilation=3)

    def forward(self, ts: list[torch.Tensor]) -> list[torch.Tensor]:
        conv = self.shared_conv2d
        pad, dil, k = conv.padding, conv.dilation[0], conv.kernel_size[0]
        same = isinstance(pad, tuple) and 2 * pad[0] == dil * (k - 1)
        if same and not torch.is_grad_enabled() and ts[0].device.type == "cpu":
            w = conv.weight.detach()[0].to(torch.float32).contiguous().numpy()  # (2, k, k)
            bias = float(conv.bias.detach()[0]) if conv.bias is not None else 0.0
            return [_spatial_att_cpu(t, w, bias, dil, int(pad[0])) for t in ts]
        out = []
        for t in ts:
            stats = torch.cat([t.mean(dim=1, keepdim=True), t.amax(dim=1, keepdim=True)], dim=1)
            out.append(torch.sigmoid(self.shared_conv2d(stats)))
        return out


def _spatial_att_cpu(
    t: torch.Tensor, w: np.ndarray, bias: float, dil: int, pad: int
) -> torch.Tensor:
    """`_SpatialAttBridge` for one skip (b, C, H, W) without autograd: (b, 1, H, W)."""
    b, _, h, wd = t.shape
    x = t.detach().to(torch.float32).permute(0, 2, 3, 1).contiguous()  # free for channels-last
    out = np.empty((b, h, wd), np.float32)
    run_parallel(_spatial_att_kernel, x.numpy(), w, np.float32(bias), dil, pad, out)
    return torch.from_numpy(out).to(t.dtype)[:, None]


@njit(parallel=True, fastmath=_FAST, cache=True)
def _spatial_att_kernel(
    x: np.ndarray, w: np.ndarray, bias: np.float32, dil: int, pad: int, out: np.ndarray
) -> None:
    # sigmoid(conv2d([mean_c x, max_c x])) of (b, H, W, C) x with a (2, k, k) kernel, stride 1:
    # one zero-padded plane per statistic, then the taps summed a row at a time (vectorised)
    # instead of mkldnn's 2 → 1 channel convolution, which is slow at 128².
    b, H, W, C = x.shape
    k = w.shape[1]
    for n in prange(b):
        S = np.zeros((2, H + 2 * pad, W + 2 * pad), np.float32)
        for yy in range(H):
            for xx in range(W):
                px = x[n, yy, xx]
                s = np.float32(0.0)
                mx = px[0]
                for c in range(C):
                    s += px[c]
                    mx = max(mx, px[c])
                S[0, yy + pad, xx + pad] = s / np.float32(C)
                S[1, yy + pad, xx + pad] = mx
        acc = np.empty(W, np.float32)
        for yy in range(H):
            acc[:] = bias
            for c in range(2):
                for i in range(k):
                    row = S[c, yy + dil * i]
                    for j in range(k):
                        wt = w[c, i, j]
                        seg = row[dil * j : dil * j + W]
                        for xx in range(W):
                            acc[xx] += wt * seg[xx]
            for xx in range(W):
                out[n, yy, xx] = np.float32(1.0) / (np.float32(1.0) + _exp(-acc[xx]))


class _SCAttBridge(nn.Module):
    """Spatial then channel attention over the skips, each with a residual (as in [16])."""

    def __init__(self, c_list: tuple[int, ...]) -> None:
        super().__init__()
        self.catt = _ChannelAttBridge(c_list)
        self.satt = _SpatialAttBridge()

    def forward(self, ts: list[torch.Tensor]) -> list[torch.Tensor]:
        spatial = [a * t for a, t in zip(self.satt(ts), ts, strict=True)]
        mixed = [s + t for s, t in zip(spatial, ts, strict=True)]
        channel = self.catt(mixed)
        return [c * m + s for c, m, s in zip(channel, mixed, spatial, strict=True)]


class UltraLightVMUNet(nn.Module):
    """UltraLight VM-UNet, ≈0.05 M parameters; input (b, 1, H, W), H and W multiples of 32.

    Args:
        in_channels: Image channels (1 for B-mode).
        num_classes: Output logit channels.
        c_list: Channels of the six stages.
        bridge: Use the spatial/channel attention bridge on the skips.
        scan: Selective-scan function for every PVM layer.
    """

    def __init__(
        self,
        *,
        in_channels: int = 1,
        num_classes: int = 1,
        c_list: tuple[int, ...] = (8, 16, 24, 32, 48, 64),
        bridge: bool = True,
        scan: ScanFn = selective_scan,
    ) -> None:
        super().__init__()
        c = c_list
        self.bridge = bridge
        self.encoder1 = nn.Conv2d(in_channels, c[0], 3, padding=1)
        self.encoder2 = nn.Conv2d(c[0], c[1], 3, padding=1)
        self.encoder3 = nn.Conv2d(c[1], c[2], 3, padding=1)
        self.encoder4 = PVMLayer(c[2], c[3], scan=scan)
        self.encoder5 = PVMLayer(c[3], c[4], scan=scan)
        self.encoder6 = PVMLayer(c[4], c[5], scan=scan)
        self.scab = _SCAttBridge(c) if bridge else None
        self.decoder1 = PVMLayer(c[5], c[4], scan=scan)
        self.decoder2 = PVMLayer(c[4], c[3], scan=scan)
        self.decoder3 = PVMLayer(c[3], c[2], scan=scan)
        self.decoder4 = nn.Conv2d(c[2], c[1], 3, padding=1)
        self.decoder5 = nn.Conv2d(c[1], c[0], 3, padding=1)
        self.ebn = nn.ModuleList(nn.GroupNorm(4, ch) for ch in c[:5])
        self.dbn = nn.ModuleList(nn.GroupNorm(4, ch) for ch in (c[4], c[3], c[2], c[1], c[0]))
        self.final = nn.Conv2d(c[0], num_classes, kernel_size=1)
        self._init_weights()

    def _init_weights(self) -> None:
        mamba_params = {
            id(p) for m in self.modules() if isinstance(m, MambaBlock) for p in m.parameters()
        }
        for m in self.modules():
            if any(id(p) in mamba_params for p in m.parameters(recurse=False)):
                continue
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Conv1d):
                nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / (m.kernel_size[0] * m.out_channels)))
            elif isinstance(m, nn.Conv2d):
                fan_out = m.kernel_size[0] * m.kernel_size[1] * m.out_channels // m.groups
                nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / fan_out))
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(b, 1, H, W) images in [0, 1] → (b, 1, H, W) logits."""
        ebn, dbn = self.ebn, self.dbn
        t1 = out = F.gelu(_norm_pool(ebn[0], self.encoder1(x)))  # H/2
        t2 = out = F.gelu(_norm_pool(ebn[1], self.encoder2(out)))  # H/4
        t3 = out = F.gelu(_norm_pool(ebn[2], self.encoder3(out)))  # H/8
        t4 = out = F.gelu(_norm_pool(ebn[3], self.encoder4(out)))  # H/16
        t5 = out = F.gelu(_norm_pool(ebn[4], self.encoder5(out)))  # H/32
        if self.scab is not None:
            t1, t2, t3, t4, t5 = self.scab([t1, t2, t3, t4, t5])
        out = F.gelu(self.encoder6(out))
        out = F.gelu(_norm(dbn[0], self.decoder1(out))) + t5
        out = F.gelu(_up(_norm(dbn[1], self.decoder2(out)))) + t4
        out = F.gelu(_up(_norm(dbn[2], self.decoder3(out)))) + t3
        out = F.gelu(_up(_norm(dbn[3], self.decoder4(out)))) + t2
        out = F.gelu(_up(_norm(dbn[4], self.decoder5(out)))) + t1
        return _up(self.final(out))


def _norm(gn: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """GroupNorm; without autograd one sample at a time, so a frame's output is bit-identical
    at every batch size (torch's channels-last GroupNorm kernel rounds differently for a batch).
    """
    if x.shape[0] == 1 or torch.is_grad_enabled():
        return gn(x)  # type: ignore[no-any-return]
    return torch.cat([gn(x[i : i + 1]) for i in range(x.shape[0])])


def _norm_pool(gn: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """`_pool(gn(x))`; without autograd on the CPU the pool is one compiled pass.

    GroupNorm itself stays torch's: a more accurate one (float64 sums) moves a trained model's
    logits by ~1e-2, because torch's channels-last kernel rounds its float32 sums coarsely.
    """
    if torch.is_grad_enabled() or x.device.type != "cpu" or x.dtype != torch.float32:
        return _pool(_norm(gn, x))
    n, c, h, w = x.shape
    out = np.empty((n, h // 2, w // 2, c), np.float32)
    for i in range(n):  # one sample at a time, as in `_norm`, pooled into one output
        src = gn(x[i : i + 1]).permute(0, 2, 3, 1)  # (1, H, W, C): a view for channels-last
        if not src.is_contiguous():
            src = src.contiguous()
        run_parallel(_pool_kernel, src.numpy(), out[i : i + 1])
    return torch.from_numpy(out).permute(0, 3, 1, 2)


@njit(parallel=True, cache=True)
def _pool_kernel(x: np.ndarray, out: np.ndarray) -> None:
    # (N, H, W, C) → (N, H/2, W/2, C) 2×2 max-pool, stride 2, vectorised over the channels
    N, Ho, Wo, C = out.shape
    for r in prange(N * Ho):
        n, yo = r // Ho, r % Ho
        for xo in range(Wo):
            for c in range(C):
                a = max(x[n, 2 * yo, 2 * xo, c], x[n, 2 * yo, 2 * xo + 1, c])
                b = max(x[n, 2 * yo + 1, 2 * xo, c], x[n, 2 * yo + 1, 2 * xo + 1, c])
                out[n, yo, xo, c] = max(a, b)


def _pool(x: torch.Tensor) -> torch.Tensor:
    """2×2 max-pool, stride 2 (H and W even): the same values as `F.max_pool2d(x, 2)`.

    The maximum of four strided views is several times faster on a CPU than the pooling kernel
    for the channels-first tensors GroupNorm hands back, and needs no index bookkeeping.
    """
    a = torch.maximum(x[:, :, 0::2, 0::2], x[:, :, 0::2, 1::2])
    return torch.maximum(a, torch.maximum(x[:, :, 1::2, 0::2], x[:, :, 1::2, 1::2]))


def _up(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)
