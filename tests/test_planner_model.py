"""Planner model: shapes, config, swap locality, masking, overfitting, determinism (CPU, small preset)."""

import json

import pytest
import torch

from planner.losses import planner_loss
from planner.model import (PRESETS, VARIANTS, AttentionBlock, ModelConfig, Planner, make_config, uses_aux,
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
    assert (cfg.image_encoder, cfg.n_blocks, cfg.n_heads, cfg.d_model) == ("resnet18", 5, 8, 64)
    assert cfg.block_axes == ("time", "feature", "time", "feature", "time")
    assert make_config("transformer", "paper").block_axes == ("time",) * 5
    assert make_config("mlp", "paper").block_axes == ()
    small = make_config("swap_aux", "small")
    assert (small.image_encoder, small.d_model, small.n_heads) == ("small_cnn", 32, 2)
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


# ---------------------------------------------------------------- swap locality

def changed_tokens(a, b):
    """(B, T, N, D) x 2 -> (B, T, N) bool: which tokens differ."""
    return (a - b).abs().amax(dim=-1) > 1e-6


def test_swap_blocks_are_local():
    torch.manual_seed(0)
    model = Planner(make_config("swap_aux", "small")).eval()
    objects, frame_mask, object_mask, images = make_inputs(B=3, all_valid=True)
    b, t, f = 1, 2, 6 + 5 * 3 + 1  # sample 1, frame t-2 s, vehicle 3's x
    perturbed = objects.clone()
    perturbed[b, t, f] += 1.5
    time_block, feature_block = model.blocks[0], model.blocks[1]
    assert (time_block.axis, feature_block.axis) == ("time", "feature")
    with torch.no_grad():
        x0, frame_valid, key_valid = model.embed(objects, frame_mask, object_mask, images)  # (B, T, N, D)
        x1, _, _ = model.embed(perturbed, frame_mask, object_mask, images)
        # the embedding (with its positional encoding) is per cell: only token (b, t, f) moves
        only_cell = torch.zeros(x0.shape[:3], dtype=torch.bool)
        only_cell[b, t, f] = True
        assert torch.equal(changed_tokens(x0, x1), only_cell)
        # time block: only (b, *, f) changes, and all T of them do
        y0, y1 = time_block(x0, frame_valid, key_valid), time_block(x1, frame_valid, key_valid)
        expected = torch.zeros_like(only_cell)
        expected[b, :, f] = True
        assert torch.equal(changed_tokens(y0, y1), expected)
        # feature block: only (b, t, *) changes, and all N of them do
        z0, z1 = feature_block(x0, frame_valid, key_valid), feature_block(x1, frame_valid, key_valid)
        expected = torch.zeros_like(only_cell)
        expected[b, t, :] = True
        assert torch.equal(changed_tokens(z0, z1), expected)


def test_attention_block_locality_on_raw_tokens():
    torch.manual_seed(0)
    cfg = make_config("swap_aux", "small")
    B, N, D = 2, 9, cfg.d_model
    x0 = torch.randn(B, T, N, D)
    x1 = x0.clone()
    x1[0, 4, 7] += torch.randn(D)
    frame_valid = torch.ones(B, T, dtype=torch.bool)
    token_valid = torch.ones(B, T, N, dtype=torch.bool)
    for axis, index in (("time", (0, slice(None), 7)), ("feature", (0, 4, slice(None)))):
        block = AttentionBlock(cfg, axis).eval()
        with torch.no_grad():
            diff = changed_tokens(block(x0, frame_valid, token_valid), block(x1, frame_valid, token_valid))
        expected = torch.zeros(B, T, N, dtype=torch.bool)
        expected[index] = True
        assert torch.equal(diff, expected), axis


@pytest.mark.parametrize("axis", ["time", "feature"])
def test_newest_only_block_equals_frame_0_of_the_full_block(axis):
    torch.manual_seed(0)
    block = AttentionBlock(make_config("swap_aux", "small"), axis).eval()
    tokens = torch.randn(3, T, 9, block.norm1.normalized_shape[0])  # (B, T, N, D)
    frame_valid = torch.ones(3, T, dtype=torch.bool)
    frame_valid[1, 2:] = False  # sample 1's old frames are missing keys
    token_valid = torch.rand(3, T, 9) > 0.3
    token_valid[..., 0] = True
    with torch.no_grad():
        full = block(tokens, frame_valid, token_valid)  # (B, T, N, D)
        newest = block(tokens, frame_valid, token_valid, newest_only=True)  # (B, 1, N, D)
    assert newest.shape == (3, 1, 9, tokens.shape[-1])
    torch.testing.assert_close(newest[:, 0], full[:, 0], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("variant", ["transformer", "swap_aux"])
def test_model_output_equals_the_unpruned_torso(variant):
    """The last block computes frame 0 only; the outputs equal running every block on every frame."""
    torch.manual_seed(0)
    model = Planner(make_config(variant, "small")).eval()
    inputs = make_inputs(B=3)
    with torch.no_grad():
        out = model(*inputs)
        x, frame_valid, key_valid = model.embed(*inputs)
        for block in model.blocks:
            x = block(x, frame_valid, key_valid)  # (B, T, N, D), every frame
        h = model.neck(model.final_norm(x)[:, 0].reshape(3, -1))
        torch.testing.assert_close(out["speed"], model.speed_head(h), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(out["lane_change"], model.lane_change_head(h).view(3, 5, 4), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("variant", ["swap_aux", "transformer"])
def test_folding_absent_columns_gives_the_same_encoding(variant):
    """Eval mode computes the leading time blocks only for columns not absent throughout: same result."""
    torch.manual_seed(0)
    model = Planner(make_config(variant, "small")).eval()
    objects, frame_mask, object_mask, images = make_inputs(B=6)
    object_mask[:] = (torch.arange(V) < torch.tensor([0, 1, 3, 5, 20, 2])[:, None])[:, None, :]  # nearest first
    object_mask[3, 4:, 5] = True  # a vehicle that was near only in old frames keeps its column live
    frame_mask[5, 3:] = False  # an episode start: its absent columns see other keys, so they stay live
    with torch.no_grad():
        folded = model.encode(objects, frame_mask, object_mask, images)
        full = model.encode(objects, frame_mask, object_mask, images, fold_absent=False)
    torch.testing.assert_close(folded, full, rtol=1e-5, atol=1e-6)


def test_swap_model_mixes_time_and_keeps_samples_apart():
    torch.manual_seed(0)
    model = Planner(make_config("swap_aux", "small")).eval()
    objects, frame_mask, object_mask, images = make_inputs(B=3)
    perturbed = objects.clone()
    perturbed[0, 4, 0] += 2.0  # sample 0, ego speed at t-4 s: reaches the outputs only via time attention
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
    assert not torch.equal(other["value_weight"], state_a["value_weight"])
