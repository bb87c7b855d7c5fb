"""Shapes, parameter counts and scan-equivalence of the two networks."""

from __future__ import annotations

import torch

from learner.seg.infer import build_model, param_count
from learner.seg.scan import selective_scan_ref
from learner.seg.unet import UNet
from learner.seg.uvmunet import PVMLayer, UltraLightVMUNet


def test_uvmunet_has_about_50k_parameters_like_the_paper():
    # The paper and [16] report 0.049 M parameters.
    assert 45_000 <= param_count(UltraLightVMUNet()) <= 55_000


def test_uvmunet_output_shape_and_fast_scan_equals_reference_scan():
    torch.manual_seed(0)
    fast = UltraLightVMUNet().eval()
    ref = UltraLightVMUNet(scan=selective_scan_ref).eval()
    ref.load_state_dict(fast.state_dict())
    x = torch.rand(2, 1, 64, 96, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        y_fast, y_ref = fast(x), ref(x)
    assert y_fast.shape == (2, 1, 64, 96)
    torch.testing.assert_close(y_fast, y_ref, rtol=1e-4, atol=1e-5)


def test_channels_last_gives_the_same_logits():
    model = build_model("uvmunet", seed=3).eval()
    x = torch.rand(1, 1, 64, 64, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        y0 = model(x)
        y1 = model.to(memory_format=torch.channels_last)(
            x.contiguous(memory_format=torch.channels_last)
        )
    torch.testing.assert_close(y0, y1, rtol=1e-4, atol=1e-4)


def test_pvm_layer_equals_four_separate_mamba_calls():
    torch.manual_seed(0)
    layer = PVMLayer(16, 24).eval()
    x = torch.randn(2, 16, 4, 5)
    with torch.no_grad():
        tokens = layer.norm(x.flatten(2).transpose(1, 2))
        parts = [layer.mamba(c) + layer.skip_scale * c for c in tokens.chunk(4, dim=2)]
        expected = layer.proj(layer.norm(torch.cat(parts, dim=2))).transpose(1, 2)
        torch.testing.assert_close(layer(x).flatten(2), expected, rtol=1e-5, atol=1e-5)


def test_unet_shapes_and_size_against_uvmunet():
    unet = UNet(base=16)
    y = unet(torch.rand(1, 1, 64, 64))
    assert y.shape == (1, 1, 64, 64)
    assert param_count(unet) > 20 * param_count(UltraLightVMUNet())


def test_build_model_is_seeded():
    a = build_model("unet", seed=5, options={"base": 4})
    b = build_model("unet", seed=5, options={"base": 4})
    c = build_model("unet", seed=6, options={"base": 4})
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
