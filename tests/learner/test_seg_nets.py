"""Shapes, parameter counts and scan-equivalence of the two networks."""

from __future__ import annotations

import pytest
import torch

from learner.seg.infer import build_model, param_count
from learner.seg.scan import selective_scan_ref
from learner.seg.unet import UNet
from learner.seg.uvmunet import MambaBlock, PVMLayer, UltraLightVMUNet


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


def test_inference_path_gives_the_logits_of_the_training_path():
    # Without autograd the fused scan kernel and the compiled spatial attention run; with it,
    # the autograd scan and torch's convolution. Both must give the same function.
    model = build_model("uvmunet", seed=4).eval()
    ref = UltraLightVMUNet(scan=selective_scan_ref).eval()
    ref.load_state_dict(model.state_dict())
    with torch.no_grad():  # a trained-looking A and D: the initial ones are too regular
        for m in model.modules():
            if isinstance(m, MambaBlock):
                m.A_log.add_(torch.randn(m.A_log.shape, generator=torch.Generator().manual_seed(5)))
                m.D.mul_(0.5)
    ref.load_state_dict(model.state_dict())
    x = torch.rand(2, 1, 64, 96, generator=torch.Generator().manual_seed(1))
    model.to(memory_format=torch.channels_last)
    with torch.inference_mode():
        y_fast = model(x.contiguous(memory_format=torch.channels_last))
    y_train = model(x)  # parameters require grad: the training forward
    assert y_train.requires_grad
    with torch.no_grad():
        y_ref = ref(x)
    torch.testing.assert_close(y_fast, y_train.detach(), rtol=0, atol=1e-4)
    torch.testing.assert_close(y_fast, y_ref, rtol=0, atol=1e-4)


@pytest.mark.parametrize("threads", [1, 2])
def test_batched_inference_is_bit_identical_per_frame(threads):
    # What `Segmenter.predict_many` relies on to give the masks of `predict` (at 256², the
    # input size; mkldnn picks a batch-dependent kernel for some convolutions on tiny images).
    model = build_model("uvmunet", seed=2).eval().to(memory_format=torch.channels_last)
    x = torch.rand(3, 1, 256, 256, generator=torch.Generator().manual_seed(3))
    x = x.contiguous(memory_format=torch.channels_last)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.inference_mode():
            batched = model(x)
            single = torch.cat([model(x[i : i + 1]) for i in range(3)])
    finally:
        torch.set_num_threads(before)
    assert torch.equal(batched, single)
