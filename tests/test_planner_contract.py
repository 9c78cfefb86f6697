"""What the README promises about the planner, written against the model's public forward only (so a torso
rewrite keeps these tests): the presets' parameter counts, and that the lane-ID images matter."""

from pathlib import Path

import pytest
import torch

from planner.model import VARIANTS, Planner, make_config

T, F, V = 6, 106, 20

# THE ONE PLACE to update when the architecture changes (and the README's parameter table with it).
PARAMETER_COUNTS = {
    "paper": {"mlp": 12_425_434, "transformer": 13_221_608, "transformer_aux": 13_221_608,
              "transformer_swap": 12_630_808, "swap_aux": 12_630_808},
    "small": {"mlp": 381_562, "transformer": 520_768, "transformer_aux": 520_768,
              "transformer_swap": 404_568, "swap_aux": 404_568},
}
README = Path(__file__).resolve().parents[1] / "README.md"


def test_parameter_counts_of_every_variant_are_pinned_and_in_the_readme():
    readme = README.read_text()
    for preset, counts in PARAMETER_COUNTS.items():
        assert set(counts) == set(VARIANTS)
        for variant, expected in counts.items():
            n = Planner(make_config(variant, preset)).num_parameters()
            assert n == expected, f"{preset} {variant}: {n} parameters; update PARAMETER_COUNTS and the README"
            assert f"| {preset} | {variant} | {n:,} |" in readme, (preset, variant)


def inputs(B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    objects = torch.randn(B, T, F, generator=g)  # (B, T, F)
    frame_mask = torch.ones(B, T, dtype=torch.bool)  # (B, T)
    object_mask = torch.rand(B, T, V, generator=g) > 0.5  # (B, T, 20)
    images = torch.rand(B, T, 100, 50, generator=g)  # (B, T, 100, 50)
    return objects, frame_mask, object_mask, images


@pytest.mark.parametrize("variant, preset", [(v, "small") for v in VARIANTS] + [("swap_aux", "paper")])
def test_images_matter_only_to_their_own_sample(variant, preset):
    """Perturb sample 1's images: every output of sample 1 moves, samples 0 and 2 do not (eval mode, so no
    batch statistics mix samples); the gradient of sample 1's outputs reaches its images and the image
    encoder, and nobody else's images."""
    torch.manual_seed(0)
    model = Planner(make_config(variant, preset)).eval()
    objects, frame_mask, object_mask, images = inputs()
    perturbed = images.clone()
    perturbed[1] = torch.rand(perturbed[1].shape, generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        before = model(objects, frame_mask, object_mask, images)
        after = model(objects, frame_mask, object_mask, perturbed)
    for key in before:
        assert not torch.allclose(before[key][1], after[key][1], rtol=0, atol=1e-6), key
        for other in (0, 2):
            assert torch.allclose(before[key][other], after[key][other], rtol=0, atol=1e-6), (key, other)

    images = images.clone().requires_grad_(True)
    out = model(objects, frame_mask, object_mask, images)
    sum(value[1].sum() for value in out.values()).backward()
    assert images.grad[1].abs().sum() > 0
    assert images.grad[0].abs().sum() == 0 and images.grad[2].abs().sum() == 0
    encoder_grads = [p.grad for p in model.image_encoder.parameters()]
    assert encoder_grads and all(g is not None for g in encoder_grads)
    assert sum(g.abs().sum() for g in encoder_grads) > 0


@pytest.mark.parametrize("variant, preset", [(v, "small") for v in VARIANTS] + [("swap_aux", "paper")])
def test_every_one_of_the_six_image_frames_matters(variant, preset):
    """Perturb one frame alone (t, t - 1 s, ..., t - 5 s in turn) of sample 1's six lane-ID images: sample 1's
    outputs move every time, the other samples' do not.

    Guards against an image path that looks only at the newest frame (or drops any one frame): the test above
    perturbs all six frames at once, so such an encoder passed it."""
    torch.manual_seed(0)
    model = Planner(make_config(variant, preset)).eval()
    objects, frame_mask, object_mask, images = inputs()
    with torch.no_grad():
        before = model(objects, frame_mask, object_mask, images)
        for frame in range(T):
            perturbed = images.clone()
            perturbed[1, frame] = 0.0  # an empty frame instead of a busy one (uniform noise would average out)
            after = model(objects, frame_mask, object_mask, perturbed)
            # random weights respond weakly (1e-6 .. 1e-5), but an input that is read changes the output's bits
            assert any(not torch.equal(before[key][1], after[key][1]) for key in before), frame
            for key in before:
                for other in (0, 2):
                    assert torch.allclose(before[key][other], after[key][other], rtol=0, atol=1e-6), (frame, key)
    images = images.clone().requires_grad_(True)
    out = model(objects, frame_mask, object_mask, images)
    sum(value[1].sum() for value in out.values()).backward()
    for frame in range(T):  # and the gradient of sample 1's outputs reaches every one of its frames
        assert images.grad[1, frame].abs().sum() > 0, frame
