"""Planner losses against hand-computed values."""

import math

import pytest
import torch

from planner.losses import (BEZIER_K, bezier_loss, bezier_points, bezier_times, bezier_weights, car_network_loss,
                            car_network_mask, class_weights_for, inverse_frequency_weights, lane_change_loss, planner_loss,
                            speed_loss, uses_aux)
from planner.model import VARIANTS, Planner, make_config


def de_casteljau(points, t):
    """Reference: repeated linear interpolation of a list of (2,) points at scalar t."""
    points = list(points)
    while len(points) > 1:
        points = [(1 - t) * a + t * b for a, b in zip(points[:-1], points[1:])]
    return points[0]


def test_bezier_points_match_de_casteljau():
    torch.manual_seed(0)
    control = torch.randn(3, 4, 2, dtype=torch.float64)  # C1..C4
    t = torch.tensor([0.0, 0.1, 0.2, 0.55, 0.8, 1.0], dtype=torch.float64)
    curve = bezier_points(control, t)  # (3, 6, 2)
    assert curve.shape == (3, 6, 2)
    for b in range(3):
        all_points = [torch.zeros(2, dtype=torch.float64)] + list(control[b])  # C0 = origin
        for j, tj in enumerate(t.tolist()):
            assert torch.allclose(curve[b, j], de_casteljau(all_points, tj), atol=1e-12)
    assert torch.allclose(curve[:, 0], torch.zeros(3, 2, dtype=torch.float64))  # B(0) = C0
    assert torch.allclose(curve[:, -1], control[:, -1])  # B(1) = C4
    # a straight line of evenly spaced control points is traced at constant speed
    line = torch.tensor([[[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0]]])
    assert torch.allclose(bezier_points(line, bezier_times(5)), torch.tensor([[[0.8 * i, 0.0] for i in range(1, 6)]]))


def test_bezier_times():
    assert torch.allclose(bezier_times(5), torch.tensor([0.2, 0.4, 0.6, 0.8, 1.0]))


def test_bezier_weights_formula():
    weights = bezier_weights(5)
    assert BEZIER_K == 5
    expected = torch.tensor([math.exp(1 / (5 - i)) - 1 for i in range(5)])
    assert torch.allclose(weights, expected)
    assert torch.allclose(weights, torch.tensor([math.exp(0.2) - 1, math.exp(0.25) - 1, math.exp(1 / 3) - 1,
                                                 math.exp(0.5) - 1, math.e - 1]))
    assert torch.isfinite(weights).all() and (weights > 0).all()
    assert (weights[1:] > weights[:-1]).all()  # farther points weigh more
    assert torch.allclose(bezier_weights(5, K=7), torch.tensor([math.exp(1 / (7 - i)) - 1 for i in range(5)]))
    with pytest.raises(ValueError):
        bezier_weights(5, K=4)  # w_4 would be exp(1/0)


def test_bezier_loss_by_hand():
    torch.manual_seed(0)
    control = torch.randn(2, 4, 2, dtype=torch.float64)
    future = torch.randn(2, 5, 2, dtype=torch.float64)
    w = [math.exp(1 / (5 - i)) - 1 for i in range(5)]
    total = 0.0
    for b in range(2):
        all_points = [torch.zeros(2, dtype=torch.float64)] + list(control[b])
        for i in range(5):
            p = de_casteljau(all_points, (i + 1) / 5)
            total += w[i] * ((p - future[b, i]) ** 2).sum().item()
    expected = total / (2 * 5 * 2)  # mean over samples, points, coordinates
    assert bezier_loss(control, future).item() == pytest.approx(expected, rel=1e-6)
    exact = bezier_points(control, bezier_times(5))
    assert bezier_loss(control, exact).item() == pytest.approx(0.0, abs=1e-12)


def test_bezier_loss_is_in_metres():
    """Hand example, points scale (20 m, 2 m): a straight 20 m curve against points 1 m to its left, the last
    also 1 m farther ahead. In metres every 1 m error costs w_i, laterally or longitudinally alike."""
    scale = torch.tensor([20.0, 2.0], dtype=torch.float64)  # [m] per unit, x and y
    control_m = torch.tensor([[[5.0, 0.0], [10.0, 0.0], [15.0, 0.0], [20.0, 0.0]]], dtype=torch.float64)
    # the curve passes x = 4, 8, 12, 16, 20 m at t = 0.2 ... 1.0 (evenly spaced control points), y = 0
    future_m = torch.tensor([[[4.0, 1.0], [8.0, 1.0], [12.0, 1.0], [16.0, 1.0], [21.0, 1.0]]], dtype=torch.float64)
    w = [math.exp(1 / (5 - i)) - 1 for i in range(5)]
    expected = (sum(w) * 1.0 ** 2 + w[4] * 1.0 ** 2) / (1 * 5 * 2)  # [m^2]: 5 lateral + 1 longitudinal errors
    loss = bezier_loss(control_m / scale, future_m / scale, points_scale=scale)
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    assert bezier_loss(control_m, future_m).item() == pytest.approx(expected, rel=1e-6)  # already metres
    # the unscaled loss would weigh the lateral metre (20 / 2)^2 = 100 times the longitudinal one
    unscaled = bezier_loss(control_m / scale, future_m / scale).item()
    assert unscaled == pytest.approx((sum(w) / 2.0 ** 2 + w[4] / 20.0 ** 2) / 10, rel=1e-6)
    outputs = {"lane_change": torch.zeros(1, 5, 4), "speed": torch.zeros(1, 5),
               "bezier": (control_m / scale).float(), "car_network": torch.zeros(1, 21, 21)}
    targets = {"lane_change": torch.zeros(1, 5, dtype=torch.long), "speed": torch.zeros(1, 5),
               "future_points": (future_m / scale).float(), "car_network": torch.zeros(1, 21, 21),
               "car_network_mask": torch.zeros(1, 21, 21, dtype=torch.bool)}
    pieces = planner_loss(outputs, targets, "swap_aux", points_scale=scale.float())
    assert pieces["bezier"].item() == pytest.approx(expected, rel=1e-5)
    weighted = planner_loss(outputs, targets, "swap_aux", points_scale=scale.float(), bezier_weight=0.1)
    assert weighted["bezier"].item() == pieces["bezier"].item()  # pieces unweighted, the total weighted
    rest = sum(pieces[k].item() for k in ("lane_change", "speed", "car_network"))
    assert weighted["total"].item() == pytest.approx(rest + 0.1 * expected, rel=1e-5)
    assert pieces["total"].item() == pytest.approx(rest + expected, rel=1e-5)


def test_car_network_loss_ignores_absent_vehicles():
    torch.manual_seed(0)
    node_valid = torch.zeros(2, 21, dtype=torch.bool)
    node_valid[0, :4] = True  # ego + 3 vehicles
    node_valid[1, :2] = True  # ego + 1 vehicle
    mask = car_network_mask(node_valid)  # (2, 21, 21)
    assert mask.shape == (2, 21, 21) and mask.sum().item() == 16 + 4
    predicted = torch.randn(2, 21, 21, requires_grad=True)
    target = torch.rand(2, 21, 21) * 10
    target_garbage = target.clone()
    target_garbage[~mask] = float("nan")  # absent vehicles' entries must never be read
    loss = car_network_loss(predicted, target_garbage, mask)
    manual = sum(((predicted[b, i, j] - target[b, i, j]) ** 2).item()
                 for b in range(2) for i in range(21) for j in range(21) if mask[b, i, j]) / 20
    assert loss.item() == pytest.approx(manual, rel=1e-5)
    loss.backward()
    assert torch.isfinite(predicted.grad).all()
    assert (predicted.grad[~mask] == 0).all()
    # changing the prediction where masked out changes nothing
    other = predicted.detach().clone()
    other[~mask] += 100.0
    assert car_network_loss(other, target, mask).item() == pytest.approx(loss.item(), rel=1e-6)
    # no vehicle at all: the loss is 0, not NaN
    none = torch.zeros(2, 21, 21, dtype=torch.bool)
    empty = car_network_loss(predicted, target_garbage, none)
    assert empty.item() == 0.0


def test_lane_change_cross_entropy_by_hand():
    torch.manual_seed(0)
    logits = torch.randn(3, 5, 4, dtype=torch.float64)
    labels = torch.randint(0, 4, (3, 5))
    log_p = torch.log_softmax(logits, dim=-1)
    terms = [-log_p[b, s, labels[b, s]].item() for b in range(3) for s in range(5)]
    assert lane_change_loss(logits, labels).item() == pytest.approx(sum(terms) / 15, rel=1e-10)
    weights = torch.tensor([0.5, 2.0, 3.0, 1.0], dtype=torch.float64)
    w = [weights[labels[b, s]].item() for b in range(3) for s in range(5)]
    expected = sum(wi * ti for wi, ti in zip(w, terms)) / sum(w)
    assert lane_change_loss(logits, labels, weights).item() == pytest.approx(expected, rel=1e-10)


def test_speed_mse_by_hand():
    predicted = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0], [0.0, 0.0, 0.0, 0.0, 0.0]])
    target = torch.tensor([[1.0, 1.0, 1.0, 1.0, 1.0], [1.0, -1.0, 2.0, 0.0, 0.0]])
    expected = (0 + 1 + 4 + 9 + 16 + 1 + 1 + 4 + 0 + 0) / 10
    assert speed_loss(predicted, target).item() == pytest.approx(expected)


def test_speed_expectile_by_hand():
    predicted = torch.tensor([[3.0, 1.0], [2.0, 2.0]])
    target = torch.tensor([[1.0, 2.0], [2.0, 5.0]])  # errors +2, -1, 0, -3
    assert speed_loss(predicted, target, 0.5).item() == pytest.approx((4 + 1 + 0 + 9) / 4)  # the MSE
    # tau = 0.25: above the target 2 x 0.75 = 1.5, below 2 x 0.25 = 0.5
    assert speed_loss(predicted, target, 0.25).item() == pytest.approx((1.5 * 4 + 0.5 * 1 + 0.5 * 9) / 4)
    assert speed_loss(predicted, target, 0.75).item() == pytest.approx((0.5 * 4 + 1.5 * 1 + 1.5 * 9) / 4)


def test_speed_expectile_fits_below_the_mean_where_a_cap_may_hold():
    """One input, the set speed 20 m/s on 80 % of its samples and a cap of 10 m/s on 20 %: the MSE's constant
    is the mean, 18; tau = 0.25 minimises 0.8 x 0.5 (c - 20)^2 + 0.2 x 1.5 (c - 10)^2, at c = 11 / 0.7."""
    target = torch.tensor([[20.0]] * 8 + [[10.0]] * 2)
    for tau, optimum in ((0.5, 18.0), (0.25, 11.0 / 0.7)):
        c = torch.zeros(1, requires_grad=True)
        optimiser = torch.optim.LBFGS([c], lr=1.0, max_iter=100, line_search_fn="strong_wolfe")

        def closure():
            optimiser.zero_grad()
            loss = speed_loss(c.expand(10, 1), target, tau)
            loss.backward()
            return loss

        optimiser.step(closure)
        assert c.item() == pytest.approx(optimum, abs=1e-4)


def test_inverse_frequency_weights():
    weights = inverse_frequency_weights([70, 10, 20, 0])
    assert torch.allclose(weights, torch.tensor([100 / (4 * 70), 100 / (4 * 10), 100 / (4 * 20), 0.0]))


def test_class_weights_for_each_choice():
    counts = [70, 10, 20, 0]  # n = 100, C = 4
    inverse = torch.tensor([100 / 280, 100 / 40, 100 / 80, 0.0])
    assert torch.equal(class_weights_for(counts, "none"), torch.ones(4))
    assert torch.allclose(class_weights_for(counts, "inverse-frequency"), inverse)
    assert torch.allclose(class_weights_for(counts, "sqrt"), inverse.sqrt())
    assert class_weights_for(counts, "sqrt")[1] == pytest.approx(2.5 ** 0.5)
    with pytest.raises(ValueError, match="unknown class weighting"):
        class_weights_for(counts, "log")


def test_unit_class_weights_are_the_plain_cross_entropy():
    logits, labels = torch.randn(6, 5, 4, generator=torch.Generator().manual_seed(3)), torch.randint(0, 4, (6, 5))
    assert torch.allclose(lane_change_loss(logits, labels, class_weights_for([1, 1, 1, 1], "none")),
                          lane_change_loss(logits, labels), rtol=0, atol=1e-7)


def random_targets(B, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "lane_change": torch.randint(0, 4, (B, 5), generator=g),
        "speed": torch.randn(B, 5, generator=g),
        "future_points": torch.randn(B, 5, 2, generator=g),
        "car_network": torch.rand(B, 21, 21, generator=g),
        "car_network_mask": torch.rand(B, 21, 21, generator=g) > 0.5,
    }


def random_outputs(B, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {"lane_change": torch.randn(B, 5, 4, generator=g), "speed": torch.randn(B, 5, generator=g),
            "bezier": torch.randn(B, 4, 2, generator=g), "car_network": torch.randn(B, 21, 21, generator=g)}


@pytest.mark.parametrize("variant", VARIANTS)
def test_total_is_sum_of_pieces(variant):
    outputs, targets = random_outputs(4), random_targets(4)
    pieces = planner_loss(outputs, targets, variant)
    main = {"lane_change", "speed", "total"}
    assert set(pieces) == (main | {"bezier", "car_network"} if uses_aux(variant) else main)
    expected = lane_change_loss(outputs["lane_change"], targets["lane_change"]) + speed_loss(outputs["speed"], targets["speed"])
    if uses_aux(variant):
        expected = expected + bezier_loss(outputs["bezier"], targets["future_points"])
        expected = expected + car_network_loss(outputs["car_network"], targets["car_network"], targets["car_network_mask"])
    assert pieces["total"].item() == pytest.approx(expected.item(), rel=1e-6)


def test_non_aux_variants_need_no_aux_targets():
    outputs, targets = random_outputs(2), random_targets(2)
    main_only = {k: targets[k] for k in ("lane_change", "speed")}
    non_aux = [v for v in VARIANTS if not uses_aux(v)]
    assert len(non_aux) == 3
    for variant in non_aux:
        pieces = planner_loss(outputs, main_only, variant)
        assert set(pieces) == {"lane_change", "speed", "total"}
        assert pieces["total"].item() == pytest.approx((pieces["lane_change"] + pieces["speed"]).item(), rel=1e-6)
        with_aux = planner_loss(outputs, targets, variant)  # aux targets present but unused
        assert pieces["total"].item() == pytest.approx(with_aux["total"].item(), rel=1e-6)
    with pytest.raises(KeyError):
        planner_loss(outputs, main_only, "swap_aux")


@pytest.mark.parametrize("variant", VARIANTS)
def test_aux_heads_get_gradient_only_in_aux_variants(variant):
    torch.manual_seed(0)
    model = Planner(make_config(variant, "small"))
    B = 2
    g = torch.Generator().manual_seed(3)
    inputs = (torch.randn(B, 6, 106, generator=g), torch.ones(B, 6, dtype=torch.bool),
              torch.ones(B, 6, 20, dtype=torch.bool), torch.rand(B, 6, 100, 50, generator=g))
    planner_loss(model(*inputs), random_targets(B), variant)["total"].backward()
    aux_grads = [p.grad for p in model.aux_head_parameters()]
    if uses_aux(variant):
        assert all(g is not None and g.abs().sum() > 0 for g in aux_grads)
    else:
        assert all(g is None or (g == 0).all() for g in aux_grads)
    main_grads = [p.grad for p in model.lane_change_head.parameters()] + [p.grad for p in model.speed_head.parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in main_grads)
