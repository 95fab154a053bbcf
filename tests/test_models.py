"""F_est: ResNet branches, early fusion, decoder, checkpoints."""

from __future__ import annotations

import pytest
import torch

from fusionmapping.checkpoint import load_checkpoint, save_checkpoint
from fusionmapping.errors import CheckpointError, ConfigError
from fusionmapping.models import (
    FUSION_VARIANTS,
    DepthNetConfig,
    FusionDepthNet,
    ResNet,
    disp_to_depth,
    encode_mask,
    load_depth_checkpoint,
    load_torchvision_state_dict,
)
from fusionmapping.models.depth import depth_to_disp
from fusionmapping.models.resnet import STAGE_NAMES

TINY = dict(width_mult=0.25, height=64, width=192)


@pytest.mark.parametrize("fusion,batch,height,width", [
    ("none", 2, 64, 192), ("ef1", 2, 64, 192), ("ef2", 2, 64, 192), ("ef3", 2, 64, 192),
    ("ef2", 1, 96, 160), ("ef2", 3, 80, 200), ("none", 1, 80, 200),  # 80 x 200: not multiples of 32
])
def test_output_shapes_and_depth_range(fusion, batch, height, width):
    torch.manual_seed(0)
    net = FusionDepthNet(DepthNetConfig(fusion=fusion, **TINY)).eval()
    with torch.no_grad():
        out = net(torch.rand(batch, 3, height, width), torch.rand(batch, 1, height, width) * 40)
    assert len(out.disp) == len(out.depth_m) == 4
    for s, (disp, depth) in enumerate(zip(out.disp, out.depth_m)):
        # scale s is 1/2**s of the input, rounded up like the strided convs
        assert disp.shape == depth.shape == (batch, 1, -(-height // 2 ** s), -(-width // 2 ** s))
        assert float(disp.min()) >= 0 and float(disp.max()) <= 1
        assert float(depth.min()) >= 0.1 - 1e-5 and float(depth.max()) <= 100.0 + 1e-3
    assert out.depth_full_m.shape == (batch, 1, height, width)
    with torch.no_grad():                # inference asks for the finest scale only: the same values
        torch.manual_seed(1)
        img, mask = torch.rand(batch, 3, height, width), torch.rand(batch, 1, height, width) * 40
        one = net(img, mask, scales=1)
        assert len(one.depth_m) == 1
        torch.testing.assert_close(one.depth_full_m, net(img, mask).depth_full_m)
    with pytest.raises(ValueError, match="at least|>= 64"):
        net(torch.rand(1, 3, 32, 96), torch.rand(1, 1, 32, 96))


def test_batch_elements_are_independent_in_eval_mode():
    torch.manual_seed(0)
    net = FusionDepthNet(DepthNetConfig(fusion="ef2", **TINY)).eval()
    img, mask = torch.rand(3, 3, 64, 192), torch.rand(3, 1, 64, 192) * 30
    with torch.no_grad():
        batched = net(img, mask).depth_full_m
        single = torch.cat([net(img[i:i + 1], mask[i:i + 1]).depth_full_m for i in range(3)])
    assert torch.allclose(batched, single, rtol=1e-4, atol=1e-4)


def test_fusion_variants_build_only_the_mask_stages_they_use_and_the_mask_matters():
    """ef-k sums mask stages 1..k into the image branch (see models/depth.py docstring)."""
    assert STAGE_NAMES == ("conv1+bn1+relu", "maxpool+layer1", "layer2", "layer3", "layer4")
    torch.manual_seed(0)
    img = torch.rand(1, 3, 64, 192)
    mask = torch.zeros(1, 1, 64, 192)
    mask[..., 30:50, :] = 12.0
    for fusion, k in zip(FUSION_VARIANTS, range(4)):
        net = FusionDepthNet(DepthNetConfig(fusion=fusion, **TINY)).eval()
        if k == 0:
            assert net.encoder.mask is None
            continue
        names = {n.split(".")[0] for n, _ in net.encoder.mask.named_parameters()}
        assert names == {"conv1", "bn1"} | {f"layer{i}" for i in range(1, k)}
        assert net.encoder.mask.conv1.in_channels == 1
        with torch.no_grad():
            a = net(img, mask).depth_full_m
            b = net(img, torch.zeros_like(mask)).depth_full_m
        assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="needs mask_depth_m"):
        FusionDepthNet(DepthNetConfig(fusion="ef1", **TINY))(img)


def test_fused_feature_is_the_sum_of_both_branches():
    torch.manual_seed(0)
    net = FusionDepthNet(DepthNetConfig(fusion="ef2", **TINY)).eval()
    enc = net.encoder
    x, m = torch.rand(2, 3, 64, 192), torch.rand(2, 1, 64, 192)
    with torch.no_grad():
        feats = enc(x, m)
        i1, m1 = enc.image.stage(1, x), enc.mask.stage(1, m)
        i2, m2 = enc.image.stage(2, i1 + m1), enc.mask.stage(2, m1)
        i3 = enc.image.stage(3, i2 + m2)
    assert torch.allclose(feats[0], i1 + m1) and torch.allclose(feats[1], i2 + m2)
    assert torch.allclose(feats[2], i3)  # stage 3 is not fused in ef2


def test_untrained_network_starts_at_init_depth():
    torch.manual_seed(0)
    img, mask = torch.rand(1, 3, 64, 192), torch.zeros(1, 1, 64, 192)
    with torch.no_grad():
        start = FusionDepthNet(DepthNetConfig(init_depth_m=10.0, **TINY)).eval()(img, mask).depth_full_m
        default = FusionDepthNet(DepthNetConfig(init_depth_m=None, **TINY)).eval()(img, mask).depth_full_m
    assert 5.0 < float(start.median()) < 20.0
    assert float(default.median()) < 1.0  # PyTorch's bias: sigmoid ~0.5 = 0.2 m (Monodepth2)


def test_untrained_network_with_the_laser_prior_returns_the_prior():
    """prior="laser": the heads correct the prior's disparity logit and start at zero, so an
    untrained network copies the laser-only depth, at every scale (area-averaged in disparity)."""
    torch.manual_seed(0)
    img, mask = torch.rand(2, 3, 64, 192), torch.zeros(2, 1, 64, 192)
    mask[..., 30:34, 20:150] = 7.5
    prior = 2.0 + 60.0 * torch.rand(2, 1, 64, 192)
    net = FusionDepthNet(DepthNetConfig(fusion="ef2", prior="laser", **TINY)).eval()
    assert net.uses_prior
    with torch.no_grad():
        out = net(img, mask, prior_depth_m=prior)
    torch.testing.assert_close(out.depth_full_m, prior, rtol=1e-4, atol=0)
    coarse = torch.nn.functional.avg_pool2d(1 / prior - 1 / 100.0, 4) + 1 / 100.0   # disparity averages
    torch.testing.assert_close(out.depth_m[2], 1 / coarse, rtol=1e-4, atol=0)
    with pytest.raises(ValueError, match="needs prior_depth_m"):
        net(img, mask)
    with pytest.raises(ConfigError, match="needs a fused variant"):
        DepthNetConfig(fusion="none", prior="laser")
    with pytest.raises(ConfigError, match="unknown depth prior"):
        DepthNetConfig(prior="mono")  # type: ignore[arg-type]


def test_correct_depth_reproduces_the_network_and_moves_a_full_resolution_prior_alike():
    """correct_depth applies a head's correction to a laser-only depth of any size: at the
    network's resolution it is the network's own depth; on a 2x prior whose pixels repeat the
    network's, with a constant correction, every 2x2 block gets its network pixel's depth."""
    torch.manual_seed(0)
    net = FusionDepthNet(DepthNetConfig(fusion="ef2", prior="laser", **TINY)).eval()
    for head in net.decoder.disp_heads:                          # a correction that is not zero
        torch.nn.init.normal_(head.weight, std=0.3)
    img, mask = torch.rand(1, 3, 64, 192), torch.zeros(1, 1, 64, 192)
    prior = 2.0 + 60.0 * torch.rand(1, 1, 64, 192)
    with torch.no_grad():
        out = net(img, mask, prior_depth_m=prior, scales=1)
        torch.testing.assert_close(net.correct_depth(prior, out.correction[0]), out.depth_full_m, rtol=1e-5, atol=0)
        assert (out.depth_full_m - prior).abs().max() > 1.0
        c = torch.full_like(prior, 0.7)
        big = net.correct_depth(prior.repeat_interleave(2, -1).repeat_interleave(2, -2), c)
        torch.testing.assert_close(big[..., ::2, ::2], net.correct_depth(prior, c), rtol=1e-5, atol=0)
        assert big.shape == (1, 1, 128, 384) and bool((big < prior.repeat_interleave(2, -1).repeat_interleave(2, -2)).all())


def test_the_confidence_prior_blends_the_laser_only_and_the_networks_own_disparity():
    """prior="confidence": each head predicts the network's own disparity and a weight w of the
    laser-only depth, and returns w * disp(P) + (1 - w) * own at every scale; w starts at 0.5, a
    saturated w returns the prior (w -> 1) or the network's own depth (w -> 0); depth_from_prior
    at the network's resolution is the network's own output."""
    torch.manual_seed(0)
    img, mask = torch.rand(2, 3, 64, 192), torch.zeros(2, 1, 64, 192)
    mask[..., 30:34, 20:150] = 7.5
    prior = 2.0 + 60.0 * torch.rand(2, 1, 64, 192)
    net = FusionDepthNet(DepthNetConfig(fusion="ef2", prior="confidence", **TINY)).eval()
    assert net.uses_prior and all(h.out_channels == 2 for h in net.decoder.disp_heads)
    disp_p = depth_to_disp(prior, 0.1, 100.0)
    with torch.no_grad():
        out = net(img, mask, prior_depth_m=prior)
        assert out.correction is None and len(out.confidence) == len(out.own_disp) == len(out.disp) == 4
        torch.testing.assert_close(out.confidence[0], torch.full_like(prior, 0.5))
        torch.testing.assert_close(out.disp[0], 0.5 * disp_p + 0.5 * out.own_disp[0])
        coarse = torch.nn.functional.avg_pool2d(disp_p, 4)
        torch.testing.assert_close(out.disp[2], 0.5 * coarse + 0.5 * out.own_disp[2])
        torch.testing.assert_close(net.depth_from_prior(prior, out), out.depth_full_m, rtol=1e-5, atol=0)
        for bias, expected in ((30.0, prior), (-30.0, disp_to_depth(out.own_disp[0], 0.1, 100.0))):
            for head in net.decoder.disp_heads:
                head.bias[1] = bias                   # the confidence channel saturates
            torch.testing.assert_close(net(img, mask, prior_depth_m=prior).depth_full_m, expected, rtol=1e-4, atol=0)
    with pytest.raises(ConfigError, match="needs a fused variant"):
        DepthNetConfig(fusion="none", prior="confidence")


def test_the_confidence_offset_shifts_w_at_inference_only():
    """confidence_offset is added to the confidence logit in eval mode (w = sigmoid(0 + 2) for an
    untrained net) and ignored in training; only the confidence prior takes it."""
    torch.manual_seed(0)
    img, mask = torch.rand(1, 3, 64, 192), torch.zeros(1, 1, 64, 192)
    prior = 2.0 + 60.0 * torch.rand(1, 1, 64, 192)
    net = FusionDepthNet(DepthNetConfig(fusion="ef2", prior="confidence", confidence_offset=2.0, **TINY))
    with torch.no_grad():
        trained = net.train()(img, mask, prior_depth_m=prior).confidence[0]
        inferred = net.eval()(img, mask, prior_depth_m=prior).confidence[0]
    torch.testing.assert_close(trained, torch.full_like(prior, 0.5))
    torch.testing.assert_close(inferred, torch.full_like(prior, float(torch.sigmoid(torch.tensor(2.0)))))
    with pytest.raises(ConfigError, match="needs prior='confidence'"):
        DepthNetConfig(fusion="ef2", prior="laser", confidence_offset=1.0)


def test_a_prior_corrected_outside_the_mask_keeps_the_laser_depth_inside_it_at_every_scale():
    torch.manual_seed(0)
    net = FusionDepthNet(DepthNetConfig(fusion="ef2", prior="laser", prior_outside_mask=True, **TINY)).eval()
    for head in net.decoder.disp_heads:
        torch.nn.init.normal_(head.weight, std=0.3)
    img, mask = torch.rand(1, 3, 64, 192), torch.zeros(1, 1, 64, 192)
    mask[..., 16:40, 16:96] = 8.0                                # 8 m inside, a block of whole coarse pixels
    prior = torch.where(mask > 0, mask, 2.0 + 60.0 * torch.rand(1, 1, 64, 192))
    with torch.no_grad():
        out = net(img, mask, prior_depth_m=prior)
    inside = mask > 0
    torch.testing.assert_close(out.depth_full_m[inside], prior[inside], rtol=1e-5, atol=0)
    assert (out.depth_full_m - prior)[~inside].abs().max() > 1.0
    for s in range(1, 4):                                        # coarse pixels wholly inside the block
        f = 2 ** s
        block = out.depth_m[s][..., 16 // f:40 // f, 16 // f:96 // f]
        torch.testing.assert_close(block, torch.full_like(block, 8.0), rtol=1e-5, atol=0)
        assert float(out.correction[s][..., 16 // f:40 // f, 16 // f:96 // f].abs().max()) == 0.0
    with pytest.raises(ConfigError, match="needs prior='laser'"):
        DepthNetConfig(fusion="ef2", prior_outside_mask=True)


def test_mask_encoding_and_disp_to_depth():
    d = torch.tensor([0.0, 0.5, 1.0, 4.0, 50.0])
    assert torch.allclose(encode_mask(d, 1.0), torch.tensor([0.0, 1.0, 1.0, 0.25, 0.02]))
    disp = torch.tensor([0.0, 1.0, 0.5])
    depth = disp_to_depth(disp, 0.1, 100.0)
    assert torch.allclose(depth[:2], torch.tensor([100.0, 0.1]))
    assert torch.allclose(1 / depth[2], torch.tensor((1 / 0.1 + 1 / 100.0) / 2))


def test_resnet18_and_34_match_torchvision_sizes_and_names():
    r18, r34 = ResNet("resnet18"), ResNet("resnet34")
    # torchvision's resnet18/34 have 11,689,512 / 21,797,672 parameters, of which fc is 513,000
    assert sum(p.numel() for p in r18.parameters()) == 11_689_512 - 513_000
    assert sum(p.numel() for p in r34.parameters()) == 21_797_672 - 513_000
    keys = set(r18.state_dict())
    for k in ("conv1.weight", "bn1.running_mean", "bn1.num_batches_tracked", "layer1.0.conv1.weight",
              "layer2.0.downsample.0.weight", "layer2.0.downsample.1.running_var", "layer4.1.bn2.bias"):
        assert k in keys
    feats = r18(torch.rand(1, 3, 64, 64))
    assert [f.shape[1] for f in feats] == [64, 64, 128, 256, 512]
    assert [f.shape[-1] for f in feats] == [32, 16, 8, 4, 2]
    with pytest.raises(ConfigError):
        ResNet("resnet50")


def test_encoder_weights_load_from_a_torchvision_style_file(tmp_path):
    torch.manual_seed(1)
    donor = ResNet("resnet18")
    state = dict(donor.state_dict())
    state["fc.weight"], state["fc.bias"] = torch.randn(1000, 512), torch.randn(1000)  # ignored
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)

    torch.manual_seed(2)
    net = FusionDepthNet(DepthNetConfig(fusion="ef2", width=192, height=64))
    ignored = load_torchvision_state_dict(net.encoder.image, path)
    assert ignored == ["fc.weight", "fc.bias"]
    for k, v in donor.state_dict().items():
        assert torch.equal(net.encoder.image.state_dict()[k], v)
    # a reduced-width model cannot take ImageNet weights: a clear error
    with pytest.raises(CheckpointError, match="width_mult"):
        load_torchvision_state_dict(FusionDepthNet(DepthNetConfig(**TINY)).encoder.image, path)
    bad = tmp_path / "bad.pth"
    torch.save({"weird.weight": torch.zeros(1)}, bad)
    with pytest.raises(CheckpointError, match="unexpected keys"):
        load_torchvision_state_dict(net.encoder.image, bad)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_torchvision_state_dict(net.encoder.image, tmp_path / "nope.pth")


def test_checkpoint_round_trip_gives_identical_predictions(tmp_path):
    torch.manual_seed(0)
    cfg = DepthNetConfig(fusion="ef3", **TINY)
    net = FusionDepthNet(cfg)
    net.train()
    net(torch.rand(2, 3, 64, 192), torch.rand(2, 1, 64, 192) * 20)  # move BN running stats
    net.eval()
    opt = torch.optim.Adam(net.parameters())
    path = tmp_path / "ckpt.pt"
    net.save_checkpoint(path, step=7, optimizer_state=opt.state_dict(), extra={"note": "x"})
    loaded, ckpt = load_depth_checkpoint(path, channels_last=False)
    assert loaded.config == cfg and ckpt.step == 7 and ckpt.extra == {"note": "x"}
    img, mask = torch.rand(1, 3, 64, 192), torch.rand(1, 1, 64, 192) * 20
    with torch.no_grad():
        expected = net(img, mask).depth_full_m
        assert torch.equal(expected, loaded(img, mask).depth_full_m)
        # the default NHWC inference copy: same numbers up to float rounding, identical again
        # against the original in the same memory format
        fast = FusionDepthNet.from_checkpoint(path)
        assert torch.allclose(fast(img, mask).depth_full_m, expected, rtol=1e-4)
        assert torch.equal(fast(img, mask).depth_full_m,
                           net.to(memory_format=torch.channels_last)(img, mask).depth_full_m)
    assert not loaded.training


@pytest.mark.parametrize("encoder", ["resnet18", "mobilenetv2"])
def test_folding_the_batch_norms_keeps_the_predictions(tmp_path, encoder):
    torch.manual_seed(0)
    net = FusionDepthNet(DepthNetConfig(fusion="ef2", encoder=encoder, prior="laser", **TINY))
    for m in net.modules():   # trained-looking statistics and affine terms, far from the (0, 1) init
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.5, 0.5)
    for head in net.decoder.disp_heads:   # a non-zero correction, so the encoder matters
        torch.nn.init.normal_(head.weight, std=0.1)
    net = net.eval().to(memory_format=torch.channels_last)
    img, mask = torch.rand(1, 3, 64, 192), torch.rand(1, 1, 64, 192) * 20
    prior = torch.rand(1, 1, 64, 192) * 30 + 1
    with torch.no_grad():
        before = net(img, mask, prior_depth_m=prior).depth_full_m
        n_bn = sum(isinstance(m, torch.nn.BatchNorm2d) for m in net.encoder.modules())
        folded = net.fold_batchnorm()
        assert folded is net and n_bn > 0
        assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.encoder.modules())
        torch.testing.assert_close(net(img, mask, prior_depth_m=prior).depth_full_m, before, rtol=1e-5, atol=1e-5)
    with pytest.raises(RuntimeError, match="folded"):
        net.train()
    with pytest.raises(RuntimeError, match="folded"):
        net.save_checkpoint(tmp_path / "x.pt")
    with pytest.raises(RuntimeError, match="eval mode"):
        FusionDepthNet(DepthNetConfig(fusion="none", **TINY)).fold_batchnorm()


def test_checkpoint_rejects_files_that_are_not_checkpoints(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"this is not a torch file")
    with pytest.raises(CheckpointError, match="junk.pt.*not a fusionmapping checkpoint"):
        load_checkpoint(junk)
    bare = tmp_path / "bare.pt"
    torch.save(ResNet("resnet18", width_mult=0.25).state_dict(), bare)
    with pytest.raises(CheckpointError, match="bare.pt.*must carry its model config"):
        load_checkpoint(bare)

    class Evil:  # pickled code is refused by weights_only loading
        def __reduce__(self):
            return (print, ("executed",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": "fusionmapping-checkpoint", "payload": Evil()}, evil)
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(evil)
    other = tmp_path / "other.pt"
    save_checkpoint(other, kind="fusionmapping.refine", model_config={}, model_state={}, step=0)
    with pytest.raises(CheckpointError, match="'fusionmapping.refine'.*expected 'fusionmapping.depth'"):
        load_depth_checkpoint(other)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_bad_configs_are_rejected():
    with pytest.raises(ConfigError):
        DepthNetConfig(fusion="ef4")  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        DepthNetConfig(min_depth_m=10, max_depth_m=1)


def test_benchmark_rows_side_by_side():
    from fusionmapping.evaluation.bench_depth import benchmark_depth_variants, format_rows

    rows = benchmark_depth_variants(height=64, width=192, width_mult=0.25, repeats=1, warmup=0, threads=1)
    assert [r.variant for r in rows] == list(FUSION_VARIANTS)
    assert rows[0].ratio_to_none == 1.0 and all(r.ratio_to_none > 0 for r in rows)
    flops = [r.gflops_per_frame for r in rows]
    assert flops == sorted(flops) and flops[0] < flops[-1]  # each fused stage adds work
    # counted FLOPs scale with the pixel count: the full-width net at 192 x 640 is Monodepth2's 16 GFLOPs
    from fusionmapping.evaluation.bench_depth import count_gflops

    net = FusionDepthNet(DepthNetConfig(fusion="none", height=64, width=64))
    assert count_gflops(net, torch.rand(1, 3, 64, 64)) * (192 * 640) / (64 * 64) == pytest.approx(16.0, rel=0.03)
    assert "| ef2 |" in format_rows(rows)
