"""The policy's network (BatchNorm folded into convolutions) and its fused image gather: both against the
obvious computation."""

import numpy as np
import pytest
import torch

from planner.inference import inference_network
from planner.model import Planner, make_config
from planner.image_layout import gather_images
from planner.normalise import image_lut


def inputs(batch: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    frame_mask = torch.ones(batch, 6, dtype=torch.bool)
    frame_mask[0, 3:] = False  # an episode start inside the history
    return {"objects": torch.randn(batch, 6, 106, generator=g), "frame_mask": frame_mask,
            "object_mask": torch.rand(batch, 6, 20, generator=g) > 0.3,
            "images": torch.rand(batch, 6, 100, 50, generator=g)}


def trained_statistics(model: torch.nn.Module) -> None:
    """BatchNorm running statistics and affine terms away from their initial (identity) values."""
    g = torch.Generator().manual_seed(1)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.rand(m.num_features, generator=g) - 0.5)
            m.running_var.copy_(0.5 + torch.rand(m.num_features, generator=g))
            m.weight.data.copy_(0.5 + torch.rand(m.num_features, generator=g))
            m.bias.data.copy_(torch.rand(m.num_features, generator=g) - 0.5)


@pytest.mark.parametrize("preset", ["small", "paper"])
def test_folded_network_gives_the_models_outputs_and_leaves_the_model_alone(preset):
    torch.manual_seed(0)
    model = Planner(make_config("swap_aux", preset))
    trained_statistics(model)
    n_norms = sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    network = inference_network(model)
    assert network is not model
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in network.modules())
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules()) == n_norms > 0
    x = inputs(3)
    with torch.inference_mode():
        expected, got = model.eval()(**x), network(**x)
    for key in expected:
        torch.testing.assert_close(got[key], expected[key], rtol=1e-4, atol=1e-4)


def test_a_network_without_batch_norm_is_used_as_it_is():
    model = Planner(make_config("transformer", "small"))
    model.image_encoder = torch.nn.Module()  # no BatchNorm anywhere
    model.image_encoder.out_dim = 32
    model.image_encoder.forward = lambda images: torch.zeros(images.shape[0], 32)
    assert inference_network(model) is model
    assert not model.training


def test_gather_images_equals_indexing_then_the_lookup_table():
    rng = np.random.default_rng(0)
    ring = rng.integers(0, 256, size=(4, 7, 100, 50), dtype=np.uint8)  # (E, S, H, W)
    rows = np.array([3, 0, 2], np.int64)
    slots = rng.integers(0, 7, size=(3, 6)).astype(np.int64)
    valid = rng.random((3, 6)) > 0.25
    lut = image_lut().copy()
    lut[0] = 0.25  # a checkpoint's table may map 0 elsewhere: frames before the start take lut[0]
    out = np.full((3, 6, 100, 50), np.nan, np.float32)
    gather_images(ring, rows, slots, valid, lut, out)
    expected = lut[np.where(valid[:, :, None, None], ring[rows[:, None], slots], 0)]
    assert np.array_equal(out, expected)


def test_the_patchify_stem_sees_every_pixel_once_and_an_old_config_keeps_its_stem():
    from planner.model import ModelConfig
    from planner.resnet import SmallCNN

    cnn = SmallCNN(6, (4, 8), stem="patch4")
    stem = cnn.layers[0]
    assert (stem.kernel_size, stem.stride) == ((4, 4), (4, 4))
    assert tuple(stem(torch.zeros(1, 6, 100, 50)).shape) == (1, 4, 25, 13)  # 50 columns padded to 52
    image = torch.zeros(1, 6, 100, 50, requires_grad=True)
    stem(image).sum().backward()
    assert bool((image.grad != 0).all())  # every pixel reaches exactly one patch, none is dropped
    old = make_config("swap_aux", "small").to_dict()
    del old["cnn_stem"]  # a checkpoint written before the field existed
    assert ModelConfig.from_dict(old).cnn_stem == "conv3x3"
    with pytest.raises(ValueError, match="stem"):
        SmallCNN(6, (4,), stem="patch3")


def test_the_trainers_image_lookup_on_cpu_equals_indexing_the_table():
    from planner.normalise import N_FEATURES, Normaliser

    lut = image_lut().copy()
    lut[7] = 0.33  # any table, not only the default
    normaliser = Normaliser(np.zeros(N_FEATURES), np.ones(N_FEATURES), 20.0, 5.0, [10.0, 2.0], 30.0, 10.0, lut=lut)
    images = torch.randint(0, 256, (3, 6, 100, 50), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    got = normaliser.images_torch(images)
    assert got.dtype == torch.float32
    assert torch.equal(got, torch.from_numpy(lut)[images.long()])


def test_the_bf16_image_lookup_gives_autocasts_values_in_channels_last():
    """--precision bf16 on the CPU: uint8 images go straight to bfloat16 in channels_last, with exactly the
    values of the float32 lookup cast to bfloat16 (what autocast would feed the first convolution)."""
    from planner.normalise import N_FEATURES, Normaliser

    lut = image_lut().copy()
    lut[7] = 0.33  # not exactly representable in bf16: rounded as torch rounds
    normaliser = Normaliser(np.zeros(N_FEATURES), np.ones(N_FEATURES), 20.0, 5.0, [10.0, 2.0], 30.0, 10.0, lut=lut)
    images = torch.randint(0, 256, (3, 6, 100, 50), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    got = normaliser.images_torch(images, "bf16")
    assert got.dtype == torch.bfloat16 and tuple(got.shape) == (3, 6, 100, 50)
    assert got.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(got, torch.from_numpy(lut)[images.long()].to(torch.bfloat16))
    assert normaliser.images_torch(images, "fp32").dtype == torch.float32
