"""Leader/follower search over the per-environment order of vehicles by arc length.

Each environment keeps `order` (slots sorted by s) and its inverse `rank`. The order changes little from
one step to the next, so an insertion sort restores it in O(N). A leader in lane k is found by walking
forward through the order from the vehicle until a vehicle occupying lane k turns up (usually within a
few places), never by comparing all pairs. A vehicle changing lanes occupies both its lanes.
For the step, `occupied_lane_leaders` finds every vehicle's leader in one backward sweep through the order
instead (same results as `leader_in_occupied_lanes`, without the per-vehicle walks and their branch misses).

Kernels take one environment's packed rows: vf = vehicle_f[e] (NF, N), vi = vehicle_i[e] (NI, N).
"""
from __future__ import annotations


from hwysim.jit import hot_kernel
from hwysim.idm import NO_LEADER_GAP
from hwysim.state import F_KAPPA, F_LC_DURATION, F_LENGTH, F_S, F_V, I_LANE, I_LANE_FROM, I_ORDER, I_RANK


@hot_kernel
def occupies(vf, vi, j, k):
    """True if vehicle slot j is (partly) in lane k."""
    if vi[I_LANE, j] == k:
        return True
    return vf[F_LC_DURATION, j] > 0.0 and vi[I_LANE_FROM, j] == k


@hot_kernel
def resort(vf, vi, count):
    """Restore order[:count] by increasing s (insertion sort, ties by slot) and refresh rank."""
    order = vi[I_ORDER]
    s = vf[F_S]
    for r in range(1, count):
        slot = order[r]
        key = s[slot]
        q = r - 1
        while q >= 0 and (s[order[q]] > key or (s[order[q]] == key and order[q] > slot)):
            order[q + 1] = order[q]
            q -= 1
        order[q + 1] = slot
    rank = vi[I_RANK]
    for r in range(count):
        rank[order[r]] = r


@hot_kernel
def _gap_to(vf, vi, lane_offset, ref_length, i, r, j, k):
    """Bumper gap [m] along lane k from slot i (rank r) to a vehicle j ahead (around the loop if need be)."""
    ds = vf[F_S, j] - vf[F_S, i]
    if ds < 0.0 or (ds == 0.0 and vi[I_RANK, j] < r):
        ds += ref_length
    scale = 1.0 - vf[F_KAPPA, i] * lane_offset[k]
    return ds * scale - 0.5 * (vf[F_LENGTH, i] + vf[F_LENGTH, j])


@hot_kernel
def find_leader(vf, vi, lane_offset, ref_length, count, i, k):
    """Nearest vehicle ahead of slot i occupying lane k.

    Returns (slot or -1, bumper-to-bumper gap [m] along lane k, leader speed [m/s]). The reference-line
    distance is scaled to lane k with the curvature at the follower (exact on a constant-curvature piece).
    """
    order = vi[I_ORDER]
    r = vi[I_RANK, i]
    for step in range(1, count):
        rr = r + step
        if rr >= count:
            rr -= count
        j = order[rr]
        if occupies(vf, vi, j, k):
            return j, _gap_to(vf, vi, lane_offset, ref_length, i, r, j, k), vf[F_V, j]
    return -1, NO_LEADER_GAP, 0.0


@hot_kernel
def find_follower(vf, vi, lane_offset, ref_length, count, i, k):
    """Nearest vehicle behind slot i occupying lane k: (slot or -1, gap [m], follower speed [m/s])."""
    order = vi[I_ORDER]
    r = vi[I_RANK, i]
    s_i = vf[F_S, i]
    for step in range(1, count):
        rr = r - step
        if rr < 0:
            rr += count
        j = order[rr]
        if occupies(vf, vi, j, k):
            ds = s_i - vf[F_S, j]
            if ds < 0.0 or (ds == 0.0 and rr > r):
                ds += ref_length
            scale = 1.0 - vf[F_KAPPA, i] * lane_offset[k]
            return j, ds * scale - 0.5 * (vf[F_LENGTH, i] + vf[F_LENGTH, j]), vf[F_V, j]
    return -1, NO_LEADER_GAP, 0.0


@hot_kernel
def left_leader(vf, vi, lane_offset, ref_length, count, i, lane):
    """The nearest vehicle ahead of slot i occupying any lane left of `lane`: (slot or -1, gap [m] along its
    lane, speed [m/s]); the leader the European rule keeps a vehicle in `lane` from passing on the right."""
    best, best_gap, best_v = -1, NO_LEADER_GAP, 0.0
    for k in range(lane + 1, lane_offset.shape[0]):
        j, g, v = find_leader(vf, vi, lane_offset, ref_length, count, i, k)
        if j >= 0 and g < best_gap:
            best, best_gap, best_v = j, g, v
    return best, best_gap, best_v


@hot_kernel
def leader_in_occupied_lanes(vf, vi, lane_offset, ref_length, count, i):
    """The closest leader over the lane(s) slot i occupies: (slot or -1, gap [m], leader speed [m/s]).

    One vehicle's query; the step finds every vehicle's at once with occupied_lane_leaders (tested equal)."""
    j, gap, v_lead = find_leader(vf, vi, lane_offset, ref_length, count, i, vi[I_LANE, i])
    if vf[F_LC_DURATION, i] > 0.0 and vi[I_LANE_FROM, i] != vi[I_LANE, i]:
        j2, gap2, v2 = find_leader(vf, vi, lane_offset, ref_length, count, i, vi[I_LANE_FROM, i])
        if gap2 < gap:
            return j2, gap2, v2
    return j, gap, v_lead


@hot_kernel
def _mark_occupied(last, vf, vi, j):
    """last[k] = j for the lane(s) slot j occupies."""
    last[vi[I_LANE, j]] = j
    if vf[F_LC_DURATION, j] > 0.0:
        last[vi[I_LANE_FROM, j]] = j


@hot_kernel
def occupied_lane_leaders(vf, vi, lane_offset, ref_length, count, last, leader, gap, left_leader, left_gap):
    """leader_in_occupied_lanes for every slot at once, by one sweep through the order from the front.

    Walking the order backwards, last[k] is the nearest vehicle ahead occupying lane k; before the sweep it
    holds each lane's rearmost occupant, the leader around the loop of the frontmost ones. The same sweep
    gives each slot's nearest leader in the lanes to the left of its lane (left_leader(i, lane), used by the
    European no-passing-on-the-right rule) at no extra search.
    last: (L,) int64 scratch; outputs leader (N,) int64 (slot or -1) and gap (N,) float64 [m] (NO_LEADER_GAP
    when none), left_leader (N,) int64 and left_gap (N,) float64 [m] likewise (-1 / NO_LEADER_GAP in the
    leftmost lane; equal to left_leader()), for slots < count.
    """
    order = vi[I_ORDER]
    n_lanes = last.shape[0]
    for k in range(n_lanes):
        last[k] = -1
    for r in range(count - 1, -1, -1):  # ends holding the lowest-ranked occupant of each lane
        _mark_occupied(last, vf, vi, order[r])
    for r in range(count - 1, -1, -1):
        i = order[r]
        lane = vi[I_LANE, i]
        j = last[lane]
        best, best_gap = -1, NO_LEADER_GAP
        if j >= 0 and j != i:  # j == i: i is the lane's only occupant
            best, best_gap = j, _gap_to(vf, vi, lane_offset, ref_length, i, r, j, lane)
        if vf[F_LC_DURATION, i] > 0.0:
            origin = vi[I_LANE_FROM, i]
            j = last[origin]
            if origin != lane and j >= 0 and j != i:
                g = _gap_to(vf, vi, lane_offset, ref_length, i, r, j, origin)
                if g < best_gap:
                    best, best_gap = j, g
        leader[i] = best
        gap[i] = best_gap
        best, best_gap = -1, NO_LEADER_GAP
        for k in range(lane + 1, n_lanes):
            j = last[k]
            if j >= 0 and j != i:
                g = _gap_to(vf, vi, lane_offset, ref_length, i, r, j, k)
                if g < best_gap:
                    best, best_gap = j, g
        left_leader[i] = best
        left_gap[i] = best_gap
        _mark_occupied(last, vf, vi, i)
