"""Planner model: shapes, config, interaction structure of the torso, masking, overfitting, determinism."""

import json

import pytest
import torch

from planner.losses import planner_loss
from planner.model import (PRESETS, VARIANTS, ModelConfig, Planner, SwapBlock, make_config, uses_aux,
                           uses_swap)

T, F, V = 6, 106, 20


def make_inputs(B=3, seed=0, all_valid=False):
    """Random normalised inputs at the real sizes; sample 1 starts 2 frames into its episode."""
    g = torch.Generator().manual_seed(seed)
    objects = torch.randn(B, T, F, generator=g)  # (B, T, F)
    frame_mask = torch.ones(B, T, dtype=torch.bool)  # (B, T)
    object_mask = torch.rand(B, T, V, generator=g) > 0.4  # (B, T, 20)
    if all_valid:
        object_mask[:] = True
    elif B > 1:
        frame_mask[1, 2:] = False
        objects[1, 2:] = 0.0
        object_mask[1, 2:] = False
    images = torch.rand(B, T, 100, 50, generator=g)  # (B, T, 100, 50)
    return objects, frame_mask, object_mask, images


def make_targets(B=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {
        "lane_change": torch.randint(0, 4, (B, 5), generator=g),
        "speed": torch.randn(B, 5, generator=g),
        "future_points": torch.randn(B, 5, 2, generator=g),
        "car_network": 2.0 * torch.rand(B, 21, 21, generator=g),
        "car_network_mask": torch.rand(B, 21, 21, generator=g) > 0.3,
    }


EXPECTED_SHAPES = {"lane_change": (5, 4), "speed": (5,), "bezier": (4, 2), "car_network": (21, 21)}


@pytest.mark.parametrize("variant", VARIANTS)
def test_output_shapes_small(variant):
    torch.manual_seed(0)
    model = Planner(make_config(variant, "small"))
    assert model.num_parameters() > 0
    out = model(*make_inputs(B=3))
    assert set(out) == set(EXPECTED_SHAPES)
    for key, shape in EXPECTED_SHAPES.items():
        assert tuple(out[key].shape) == (3, *shape), key
        assert torch.isfinite(out[key]).all(), key
    assert torch.allclose(out["car_network"], out["car_network"].transpose(1, 2))


@pytest.mark.parametrize("variant", VARIANTS)
def test_output_shapes_paper(variant):
    torch.manual_seed(0)
    model = Planner(make_config(variant, "paper")).eval()
    assert model.num_parameters() > 1_000_000  # ResNet-18 alone is ~11 M
    with torch.no_grad():
        out = model(*make_inputs(B=2))
    for key, shape in EXPECTED_SHAPES.items():
        assert tuple(out[key].shape) == (2, *shape), key
        assert torch.isfinite(out[key]).all(), key


def test_paper_preset_numbers():
    cfg = make_config("swap_aux", "paper")
    assert (cfg.image_encoder, cfg.n_blocks, cfg.n_heads, cfg.attn_dim) == ("resnet18", 5, 8, 512)
    assert cfg.block_axes == ("time", "feature", "time", "feature", "time")
    assert make_config("transformer", "paper").block_axes == ("time",) * 5
    assert make_config("mlp", "paper").block_axes == ()
    small = make_config("swap_aux", "small")
    assert (small.image_encoder, small.attn_dim, small.n_heads) == ("small_cnn", 64, 2)
    assert 2 <= small.n_blocks <= 4


def test_variant_flags():
    assert [uses_aux(v) for v in VARIANTS] == [False, False, True, False, True]
    assert [uses_swap(v) for v in VARIANTS] == [False, False, False, True, True]


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("variant", VARIANTS)
def test_config_round_trip(variant, preset):
    cfg = make_config(variant, preset)
    data = json.loads(json.dumps(cfg.to_dict()))
    assert ModelConfig.from_dict(data) == cfg


def test_unknown_names_raise():
    for call, allowed in [
        (lambda: make_config("lstm", "small"), "swap_aux"),
        (lambda: make_config("swap_aux", "huge"), "small"),
        (lambda: ModelConfig(variant="nope"), "transformer_swap"),
        (lambda: make_config("swap_aux", "small", image_encoder="vit"), "resnet18"),
        (lambda: uses_aux("nope"), "mlp"),
    ]:
        with pytest.raises(ValueError) as info:
            call()
        message = str(info.value)
        assert "\n" not in message and allowed in message
    with pytest.raises(ValueError, match="unknown ModelConfig keys"):
        ModelConfig.from_dict({**make_config("mlp", "small").to_dict(), "colour": "red"})
    with pytest.raises(ValueError, match="divisible"):
        make_config("swap_aux", "small", n_heads=5)


def test_wrong_input_shape_raises():
    model = Planner(make_config("swap_aux", "small"))
    objects, frame_mask, object_mask, images = make_inputs(B=2)
    with pytest.raises(ValueError, match="objects"):
        model(objects[:, :, :100], frame_mask, object_mask, images)
    with pytest.raises(ValueError, match="images"):
        model(objects, frame_mask, object_mask, images[:, :, :64])


# ---------------------------------------------------------------- interaction structure

def changed(a, b):
    """(B, T, F) x 2 -> (B, T, F) bool: which cells differ."""
    return (a - b).abs() > 1e-6


def block_inputs(B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, T, F, generator=g)  # (B, T, F), positional table already added
    return x, torch.ones(B, T, dtype=torch.bool), torch.ones(B, F, dtype=torch.bool)


def test_paper_preset_attention_width():
    cfg = make_config("swap_aux", "paper")
    assert (cfg.attn_dim, cfg.n_heads) == (512, 8)  # the paper's q/k/v 512 wide, 8 heads
    model = Planner(cfg)
    time_block, feature_block = model.blocks[0], model.blocks[1]
    assert tuple(time_block.qkv.weight.shape) == (3 * 512, F)  # frame tokens of width F -> q, k, v
    assert tuple(feature_block.qkv.weight.shape) == (3 * 512, T)  # feature tokens of width T -> q, k, v
    assert tuple(time_block.proj.weight.shape) == (F, 512) and tuple(feature_block.proj.weight.shape) == (T, 512)


@pytest.mark.parametrize("variant", VARIANTS)
def test_attention_runs_over_the_paper_tokens(variant, monkeypatch):
    """Every attention call of a forward pass: time blocks attend over T frame tokens, feature blocks over F
    feature tokens (swap variants alternate, starting with time); mlp calls no attention at all."""
    seen = []
    original = torch.nn.functional.scaled_dot_product_attention

    def spy(q, k, v, **kwargs):
        seen.append((tuple(q.shape), tuple(k.shape)))  # queries and keys, (B, H, L, A / H) each
        return original(q, k, v, **kwargs)

    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", spy)
    torch.manual_seed(0)
    cfg = make_config(variant, "small")
    model = Planner(cfg).eval()
    with torch.no_grad():
        model(*make_inputs(B=2))
    head = cfg.attn_dim // cfg.n_heads
    # a feature block attends in its token width plus one (T + 1 = 7 < head width; see the next test), padded
    # with zero columns to 16 (ATTENTION_WIDTH_MULTIPLE), with its heads' queries as one sequence of H F queries
    # over the F feature tokens shared by every head
    time_call = ((2, cfg.n_heads, T, head), (2, cfg.n_heads, T, head))
    feature_call = ((2, 1, cfg.n_heads * F, 16), (2, 1, F, 16))
    expected = [time_call if axis == "time" else feature_call for axis in cfg.block_axes]
    assert seen == expected
    if variant == "mlp":
        assert seen == [] and not any(isinstance(m, SwapBlock) for m in model.modules())
    elif uses_swap(variant):
        assert cfg.block_axes[:3] == ("time", "feature", "time")
    else:
        assert set(cfg.block_axes) == {"time"}


def test_time_block_mixes_the_features_of_a_frame_token():
    """Only frame 0 is a key: frame 3's output depends on frame 3 alone, and on all 106 of its features."""
    torch.manual_seed(0)
    block = SwapBlock(make_config("transformer", "small"), "time").eval()
    x, frame_valid, feature_valid = block_inputs()
    frame_valid[:, 1:] = False
    perturbed = x.clone()
    perturbed[1, 3, 6 + 5 * 2 + 1] += 1.5  # sample 1, frame t-3 s, vehicle 2's x
    with torch.no_grad():
        diff = changed(block(x, frame_valid, feature_valid), block(perturbed, frame_valid, feature_valid))
    expected = torch.zeros(3, T, F, dtype=torch.bool)
    expected[1, 3, :] = True  # the whole frame token, no other frame, no other sample
    assert torch.equal(diff, expected)
    # with every frame a key, the perturbation reaches every frame and feature of sample 1 (attention)
    frame_valid[:] = True
    with torch.no_grad():
        diff = changed(block(x, frame_valid, feature_valid), block(perturbed, frame_valid, feature_valid))
    expected[1] = True
    assert torch.equal(diff, expected)


def test_feature_block_mixes_the_time_steps_of_a_feature_token():
    """Only the ego features are keys: a vehicle feature's output depends on its own 6 values alone."""
    torch.manual_seed(0)
    block = SwapBlock(make_config("swap_aux", "small"), "feature").eval()
    x, frame_valid, feature_valid = block_inputs()
    feature_valid[:, 6:] = False
    f = 6 + 5 * 4 + 0  # vehicle 4's speed
    perturbed = x.clone()
    perturbed[2, 1, f] -= 2.0
    with torch.no_grad():
        diff = changed(block(x, frame_valid, feature_valid), block(perturbed, frame_valid, feature_valid))
    expected = torch.zeros(3, T, F, dtype=torch.bool)
    expected[2, :, f] = True  # the whole feature token (all 6 frames), no other feature, no other sample
    assert torch.equal(diff, expected)
    feature_valid[:] = True
    with torch.no_grad():
        diff = changed(block(x, frame_valid, feature_valid), block(perturbed, frame_valid, feature_valid))
    expected[2] = True
    assert torch.equal(diff, expected)


@pytest.mark.parametrize("axis", ["time", "feature"])
def test_blocks_are_equivariant_over_their_tokens_only(axis):
    """A time block commutes with reordering frames (its tokens), not features; a feature block the reverse."""
    torch.manual_seed(0)
    block = SwapBlock(make_config("swap_aux", "small"), axis).eval()
    x, frame_valid, feature_valid = block_inputs()
    frames, features = torch.randperm(T), torch.randperm(F)
    with torch.no_grad():
        y = block(x, frame_valid, feature_valid)
        by_frames = block(x[:, frames], frame_valid, feature_valid)
        by_features = block(x[:, :, features], frame_valid, feature_valid)
    tokens, channels = (by_frames, by_features) if axis == "time" else (by_features, by_frames)
    reference_tokens, reference_channels = ((y[:, frames], y[:, :, features]) if axis == "time"
                                            else (y[:, :, features], y[:, frames]))
    torch.testing.assert_close(tokens, reference_tokens, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(channels, reference_channels, atol=1e-3)


@pytest.mark.parametrize("variant", [v for v in VARIANTS if v != "mlp"])
def test_features_interact_in_every_attention_variant(variant):
    """The issue's probe: the ego speed now moves every one of the 6 x 106 torso outputs of its sample."""
    torch.manual_seed(0)
    model = Planner(make_config(variant, "small")).eval()
    objects, frame_mask, object_mask, images = make_inputs(B=3, all_valid=True)
    perturbed = objects.clone()
    perturbed[0, 0, 0] += 1.0  # sample 0, ego speed now
    with torch.no_grad():
        y0 = model.torso(*model.embed(objects, frame_mask, object_mask))
        y1 = model.torso(*model.embed(perturbed, frame_mask, object_mask))
    diff = changed(y0, y1)
    assert diff[0].all() and not diff[1:].any()


@pytest.mark.parametrize("n_blocks", [1, 2, 3, 4])
def test_torso_keeps_the_readout_orientation_for_any_depth(n_blocks):
    torch.manual_seed(0)
    model = Planner(make_config("swap_aux", "small", n_blocks=n_blocks)).eval()
    inputs = make_inputs(B=2)
    x, frame_valid, feature_valid = model.embed(*inputs[:3])
    assert tuple(model.torso(x, frame_valid, feature_valid).shape) == (2, T, F)
    with torch.no_grad():
        assert tuple(model(*inputs)["speed"].shape) == (2, 5)


def test_positional_table_is_added_before_the_torso():
    torch.manual_seed(0)
    model = Planner(make_config("transformer", "small")).eval()
    objects, frame_mask, object_mask, images = make_inputs(B=2, all_valid=True)
    with torch.no_grad():
        x, _, _ = model.embed(objects, frame_mask, object_mask)
    torch.testing.assert_close(x, objects + model.position)


def test_swap_model_mixes_time_and_keeps_samples_apart():
    torch.manual_seed(0)
    model = Planner(make_config("swap_aux", "small")).eval()
    objects, frame_mask, object_mask, images = make_inputs(B=3)
    perturbed = objects.clone()
    perturbed[0, 4, 0] += 2.0  # sample 0, ego speed at t-4 s
    with torch.no_grad():
        out0 = model(objects, frame_mask, object_mask, images)
        out1 = model(perturbed, frame_mask, object_mask, images)
    for key in out0:
        assert not torch.allclose(out0[key][0], out1[key][0]), key
        assert torch.equal(out0[key][1:], out1[key][1:]), key


@pytest.mark.parametrize("variant", VARIANTS)
def test_absent_cells_are_ignored(variant):
    """Values in absent vehicle slots and in frames before the episode start do not change anything."""
    torch.manual_seed(0)
    model = Planner(make_config(variant, "small")).eval()
    objects, frame_mask, object_mask, images = make_inputs(B=3)
    garbage = objects.clone()
    vehicle_cells = (~object_mask)[..., None].expand(3, T, V, 5).reshape(3, T, V * 5)  # (B, T, 100)
    garbage[:, :, 6:][vehicle_cells] = 1e3
    garbage[1, 2:] = float("nan")  # sample 1's frames before the episode start
    empty_mask = torch.zeros_like(object_mask)  # no vehicle anywhere
    with torch.no_grad():
        out0 = model(objects, frame_mask, object_mask, images)
        out1 = model(garbage, frame_mask, object_mask, images)
        out_empty = model(objects, frame_mask, empty_mask, images)
    for key in out0:
        assert torch.allclose(out0[key], out1[key], atol=1e-5), key
        assert torch.isfinite(out_empty[key]).all(), key
    model.train()
    planner_loss(model(garbage, frame_mask, object_mask, images), make_targets(B=3), variant)["total"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


# ---------------------------------------------------------------- training behaviour

@pytest.mark.parametrize("variant", VARIANTS)
def test_overfits_one_batch(variant):
    torch.manual_seed(0)
    model = Planner(make_config(variant, "small"))
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    inputs, targets = make_inputs(B=4), make_targets(B=4)
    first = None
    for step in range(300):
        loss = planner_loss(model(*inputs), targets, variant)["total"]
        first = loss.item() if first is None else first
        if loss.item() < first / 10:
            break
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert loss.item() < first / 10, (variant, first, loss.item())


def test_same_seed_same_weights_and_loss():
    def build_and_loss():
        torch.manual_seed(123)
        model = Planner(make_config("swap_aux", "small"))
        loss = planner_loss(model(*make_inputs(B=2)), make_targets(B=2), "swap_aux")["total"]
        return model.state_dict(), loss.item()

    state_a, loss_a = build_and_loss()
    state_b, loss_b = build_and_loss()
    assert state_a.keys() == state_b.keys()
    assert all(torch.equal(state_a[k], state_b[k]) for k in state_a)
    assert loss_a == loss_b
    torch.manual_seed(124)
    other = Planner(make_config("swap_aux", "small")).state_dict()
    assert not torch.equal(other["position"], state_a["position"])


@pytest.mark.parametrize("preset", PRESETS)
def test_feature_attention_through_the_token_width_is_the_textbook_attention(preset):
    """The feature block computes attention through its token width (queries x M_h, keys and values x, all
    (B, H, F, T + 1)); outputs and weight gradients equal the textbook q/k/v form with the same weights."""
    torch.manual_seed(1)
    model = Planner(make_config("swap_aux", preset)).double()
    assert [block.through_token_width for block in model.blocks] == [axis == "feature" for axis in model.cfg.block_axes]
    block = model.blocks[1]
    g = torch.Generator().manual_seed(2)
    seq = torch.randn(4, F, T, generator=g, dtype=torch.float64)  # (B, F, T) feature tokens
    key_valid = torch.rand(4, F, generator=g) > 0.4
    key_valid[:, :6] = True  # the ego features are always valid keys
    results = []
    for attend in (block.attention_through_heads, block.attention_through_token_width):
        block.zero_grad(set_to_none=True)
        out = attend(seq, key_valid)  # (B, F, T)
        (out * torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)).sum().backward()
        grads = [p.grad.clone() for p in (block.qkv.weight, block.qkv.bias, block.proj.weight, block.proj.bias)]
        results.append((out.detach(), grads))
    (out_a, grads_a), (out_b, grads_b) = results
    torch.testing.assert_close(out_b, out_a, rtol=1e-9, atol=1e-10)
    for grad_b, grad_a in zip(grads_b, grads_a):
        torch.testing.assert_close(grad_b, grad_a, rtol=1e-9, atol=1e-10)
