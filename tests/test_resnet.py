"""The paper preset's ResNet-18 encoder: its stem against torchvision's order, and its CPU memory layout against
the plain one (the same function, values and gradients)."""

import copy

import torch

from planner.resnet import ResNet18


def test_the_stem_pools_before_its_relu_and_computes_torchvisions_stem_and_its_gradients():
    torch.manual_seed(0)
    encoder = ResNet18(6).double()
    conv, norm, pool, relu = encoder.stem
    assert isinstance(pool, torch.nn.MaxPool2d) and isinstance(relu, torch.nn.ReLU)
    reference = torch.nn.Sequential(copy.deepcopy(conv), copy.deepcopy(norm), torch.nn.ReLU(), copy.deepcopy(pool))
    x = torch.randn(4, 6, 100, 50, dtype=torch.float64)  # training mode: BN on the batch's statistics
    ours, theirs = encoder.stem(x), reference(x)
    assert tuple(ours.shape) == (4, 64, 25, 13)
    assert torch.equal(ours, theirs) and (ours == 0).any() and (ours > 0).any()
    weights = torch.randn_like(ours)
    (ours * weights).sum().backward()
    (theirs * weights).sum().backward()
    for mine, torchvision in [(conv, reference[0]), (norm, reference[1])]:
        for a, b in zip(mine.parameters(), torchvision.parameters()):
            torch.testing.assert_close(a.grad, b.grad, rtol=0, atol=1e-12)


def test_the_stems_weights_keep_the_names_a_checkpoint_from_before_has():
    names = [name for name in ResNet18(6).state_dict() if name.startswith("stem.")]
    assert names == ["stem.0.weight", "stem.1.weight", "stem.1.bias", "stem.1.running_mean", "stem.1.running_var",
                     "stem.1.num_batches_tracked"]


def test_the_cpu_layout_puts_the_last_two_stages_in_nchw_and_computes_the_same_function_and_gradients():
    torch.manual_seed(0)
    plain = ResNet18(6).double()
    laid_out = copy.deepcopy(plain).use_cpu_layout()
    channels_last = torch.channels_last
    assert laid_out.stem[0].weight.is_contiguous(memory_format=channels_last)
    assert laid_out.stages[1][0].conv1.weight.is_contiguous(memory_format=channels_last)
    for stage in laid_out.stages[2:]:
        conv = stage[0].conv1.weight
        assert conv.is_contiguous() and not conv.is_contiguous(memory_format=channels_last)
    assert plain.contiguous_from_stage == 4 and laid_out.contiguous_from_stage == 2
    x = torch.randn(3, 6, 100, 50, dtype=torch.float64)
    a, b = plain(x), laid_out(x.contiguous(memory_format=channels_last))  # training mode
    torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    a.square().sum().backward()
    b.square().sum().backward()
    for (name, p), q in zip(plain.named_parameters(), laid_out.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-9, atol=1e-9, msg=name)
    laid_out.load_state_dict(plain.state_dict())  # a checkpoint loads into either layout
