"""NVS models and losses: every variant runs and passes gradients to every branch, a tiny batch is over-fitted,
the perceptual loss loads local weights only, and the datasets (store and RGB-D folder) give consistent pairs."""

from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from piv3etl.config import NVSConfig
from piv3etl.errors import ConfigError
from piv3etl.nvs.data import RGBDPairs, folder_sequences, split_frames
from piv3etl.nvs.losses import PatchDiscriminator, VGG16Features, generator_losses, load_vgg, lsgan_d_loss
from piv3etl.nvs.models import VARIANTS, NVSGenerator
from piv3etl.nvs.warp import inverse_warp
from piv3etl.sample.rgbd import write_rgbd_sequence

S = 32


@pytest.fixture(scope="module")
def rgbd(tmp_path_factory):
    return write_rgbd_sequence(tmp_path_factory.mktemp("rgbd") / "seq", frames=12, size=(64, 48))


@pytest.fixture(scope="module")
def batch(rgbd):
    ds = RGBDPairs(functools.partial(folder_sequences, [rgbd]), size=S, short_side=S)
    b = next(iter(DataLoader(ds, batch_size=4, shuffle=False)))
    return {k: v.float() if isinstance(v, torch.Tensor) and v.dtype == torch.bool else v for k, v in b.items()}


def run(gen, b):
    return gen(b["src"], b["T_src_to_tgt"], b["K"], b["depth_src"] * b["valid_src"], b["depth_tgt"] * b["valid_tgt"])


@pytest.mark.parametrize("name", list(VARIANTS))
def test_every_variant_passes_gradients_to_every_branch(name, batch):
    torch.manual_seed(0)
    gen = NVSGenerator(name, size=S, base_channels=8, points=16)
    disc = PatchDiscriminator(8)
    out = run(gen, batch)
    assert out["output"].shape == batch["tgt"].shape and out["depth"].min() >= 0.5
    terms = generator_losses(out, batch["tgt"], disc(out["output"]), l1_weight=10, gan_weight=2, vgg_weight=0, vgg=None)
    terms["total"].backward()
    for part in (gen.encoder, gen.pixel_decoder, gen.mask_decoder, gen.depth_decoder):
        grads = [p.grad for p in part.parameters()]
        assert all(g is not None for g in grads)
    # the branches that shape the output get a non-zero signal (depth only where it is used for warping)
    assert any(float(p.grad.abs().sum()) > 0 for p in gen.pixel_decoder.parameters())
    assert any(float(p.grad.abs().sum()) > 0 for p in gen.mask_decoder.parameters())
    if VARIANTS[name].depth in ("pred", "mean"):
        assert any(float(p.grad.abs().sum()) > 0 for p in gen.depth_decoder.parameters())
    lsgan_d_loss(disc(batch["tgt"]), disc(out["output"].detach())).backward()
    assert all(p.grad is not None for p in disc.parameters())


@pytest.mark.slow
def test_a_tiny_batch_is_overfitted(batch):
    """Two pairs, 250 Adam steps: the L1 of the final output falls by more than 90 % (measured: 0.065 → ~0.005)."""
    tiny = {k: v[:2] if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    torch.manual_seed(0)
    gen = NVSGenerator("baseline", size=S, base_channels=16, points=32)
    opt = torch.optim.Adam(gen.parameters(), lr=2e-3)
    losses = []
    for _ in range(250):
        terms = generator_losses(run(gen, tiny), tiny["tgt"], None, l1_weight=10, gan_weight=0, vgg_weight=0, vgg=None)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        losses.append(float(terms["l1_final"].detach()))
    assert losses[-1] < 0.1 * losses[0], (losses[0], losses[-1])


def test_nd_tgt_warp_with_ground_truth_depth_is_near_the_target(batch):
    warped, valid = inverse_warp(
        batch["src"], batch["depth_tgt"] * batch["valid_tgt"], torch.linalg.inv(batch["T_src_to_tgt"]), batch["K"]
    )
    err = ((warped - batch["tgt"]).abs() * valid).sum() / (valid.sum() * 3)
    assert float(valid.mean()) > 0.7 and float(err) < 0.06


def test_vgg_needs_a_local_file_and_loads_torchvision_layout(tmp_path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert load_vgg(None) is None and load_vgg(str(tmp_path / "missing.pth")) is None
    assert sum("perceptual loss is off" in str(w.message) for w in caught) == 2
    torch.manual_seed(0)
    weights = {f"features.{k}": v for k, v in VGG16Features().features.state_dict().items()}
    weights["classifier.0.weight"] = torch.zeros(2, 2)  # ignored
    torch.save(weights, tmp_path / "vgg16.pth")
    vgg = load_vgg(str(tmp_path / "vgg16.pth"))
    a, b = torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32)
    taps = vgg(a)
    assert [t.shape[1] for t in taps] == [64, 128, 256, 512]
    out = {"output": a, "warped": a, "warp_valid": torch.ones(1, 1, 32, 32), "pixels": a}
    same = generator_losses(out, a, None, l1_weight=10, gan_weight=0, vgg_weight=0.5, vgg=vgg)
    other = generator_losses(out, b, None, l1_weight=10, gan_weight=0, vgg_weight=0.5, vgg=vgg)
    assert float(same["vgg"]) == 0.0 and float(other["vgg"]) > 0
    torch.save({"features.0.weight": torch.zeros(64, 3, 3, 3)}, tmp_path / "bad.pth")  # most layers missing
    with pytest.raises(ValueError, match="not a VGG16"):
        load_vgg(str(tmp_path / "bad.pth"))


def test_folder_pairs_split_crop_and_intrinsics(rgbd):
    factory = functools.partial(folder_sequences, [rgbd])
    train = RGBDPairs(factory, size=S, max_gap=3, frames=split_frames(0.25, "train"))
    test = RGBDPairs(factory, size=S, max_gap=3, frames=split_frames(0.25, "test"))
    train_frames = {f for _, i, j in train.pairs for f in (i, j)}
    test_frames = {f for _, i, j in test.pairs for f in (i, j)}
    assert train_frames == set(range(9)) and test_frames == {9, 10, 11} and not train_frames & test_frames
    assert all(0 < abs(i - j) <= 3 for _, i, j in train.pairs)
    item = train[0]
    seq = train.sequences[0]
    # a centre crop of 48-px-high frames to 32 px: the principal point moves by the crop offset
    assert float(item["K"][0, 2]) == pytest.approx(seq.K[0, 2] - 16) and float(item["K"][1, 2]) == pytest.approx(
        seq.K[1, 2] - 8
    )
    assert item["depth_src"].max() < 5 and item["valid_src"].all()
    rand = RGBDPairs(factory, size=S, random_crop=True, seed=3)
    assert torch.equal(rand[5]["src"], rand[5]["src"])  # reproducible
    assert not torch.equal(rand[5]["src"], rand[5 + len(rand)]["src"])  # another epoch, another crop


@pytest.mark.slow
def test_store_pairs_in_multi_worker_loader(rgbd, tmp_path):
    """The sample's ZED recording through the store, with 2 DataLoader workers (arrays opened per worker)."""
    from piv3etl.ingest.run import ingest_in_process
    from piv3etl.nvs.data import open_store_sequences, store_sequence_specs, store_sequences
    from piv3etl.sample import make_sample

    capture = tmp_path / "cap"
    make_sample(capture, scenes=1, seed=2, zed_pairs=0)
    ingest_in_process(capture, tmp_path / "store")
    seqs = store_sequences(tmp_path / "store")
    assert len(seqs) == 1 and seqs[0].length > 100
    # Manifests read once here; forked workers only open the arrays (the Delta reader cannot run after a fork).
    specs = store_sequence_specs(tmp_path / "store")
    ds = RGBDPairs(functools.partial(open_store_sequences, tmp_path / "store", specs), size=64, max_gap=2)
    single = [ds[i]["tgt"] for i in range(4)]
    loader = DataLoader(ds, batch_size=2, num_workers=2, shuffle=False)
    multi = [t for k, b in zip(range(2), loader) for t in b["tgt"]]
    assert all(torch.equal(a, b) for a, b in zip(single, multi))
    item = ds[0]
    T = item["T_src_to_tgt"].numpy()
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4) and abs(T[:3, 3]).max() < 1.0  # metres


def test_config_rejects_unknown_variants():
    with pytest.raises(ConfigError, match="nd-tgt"):
        NVSConfig(variant="nope")
