"""Compiled kernels for the simulator's pairwise work, the part numpy does slowly.

Pairwise arrays are ``(B, U, U)`` with a short last axis (the units of one combat), where numpy's
per-call overhead dominates; these loops, compiled by Numba, do the same arithmetic in float32
in one pass. Each kernel is a pure function of its arrays (ties go to the lowest unit index), so
combats stay independent of each other and of the batch size.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_F32_INF = np.float32(np.inf)


@njit(cache=True)
def pairwise(pos, half):
    """Offsets dx, dy from row unit to column unit, centre distances and box edge-to-edge distances."""
    b_count, u_count = pos.shape[0], pos.shape[1]
    dx = np.empty((b_count, u_count, u_count), np.float32)
    dy = np.empty_like(dx)
    centre = np.empty_like(dx)
    edge = np.empty_like(dx)
    zero = np.float32(0.0)
    for b in range(b_count):
        for i in range(u_count):
            xi, yi = pos[b, i, 0], pos[b, i, 1]
            for j in range(u_count):
                ddx = pos[b, j, 0] - xi
                ddy = pos[b, j, 1] - yi
                dx[b, i, j] = ddx
                dy[b, i, j] = ddy
                centre[b, i, j] = np.sqrt(ddx * ddx + ddy * ddy)
                gx = max(abs(ddx) - (half[i, 0] + half[j, 0]), zero)
                gy = max(abs(ddy) - (half[i, 1] + half[j, 1]), zero)
                edge[b, i, j] = np.sqrt(gx * gx + gy * gy)
    return dx, dy, centre, edge


@njit(cache=True)
def push_apart(pos, dx, dy, centre, radius, movable, obstacle):
    """Move each movable ground unit half the overlap away from every obstacle it overlaps.

    Coincident centres are pushed along x, away from the other unit's index, so the result is
    deterministic. Returns whether anything moved.
    """
    b_count, u_count = pos.shape[0], pos.shape[1]
    moved = False
    half = np.float32(0.5)
    for b in range(b_count):
        for i in range(u_count):
            if not movable[b, i]:
                continue
            px = np.float32(0.0)
            py = np.float32(0.0)
            for j in range(u_count):
                if j == i or not obstacle[b, j]:
                    continue
                overlap = radius[i] + radius[j] - centre[b, i, j]
                if overlap <= 0:
                    continue
                d = centre[b, i, j]
                if d > 1e-3:
                    px -= overlap * dx[b, i, j] / d
                    py -= overlap * dy[b, i, j] / d
                else:
                    px -= overlap * (np.float32(1.0) if j > i else np.float32(-1.0))
            if px != 0 or py != 0:
                pos[b, i, 0] += px * half
                pos[b, i, 1] += py * half
                moved = True
    return moved


@njit(cache=True)
def nearest_k(centre, valid, units, group, k, exclude_self):
    """For each unit of ``units``: the ``k`` nearest members of ``group`` with ``valid[b, member]``
    (itself left out when ``exclude_self``), as global indices (-1 where there are fewer), by
    centre distance, closest first; equal distances keep the lower index first."""
    b_count, n, g = centre.shape[0], units.shape[0], group.shape[0]
    idx = np.full((b_count, n, k), -1, np.int64)
    best = np.empty(k, np.float32)
    for b in range(b_count):
        for a in range(n):
            me = units[a]
            count = 0
            for m in range(g):
                j = group[m]
                if (exclude_self and j == me) or not valid[b, j]:
                    continue
                d = centre[b, me, j]
                if count == k and not d < best[k - 1]:
                    continue
                q = count if count < k else k - 1  # the free (or dropped) slot at the end
                while q > 0 and best[q - 1] > d:
                    best[q] = best[q - 1]
                    idx[b, a, q] = idx[b, a, q - 1]
                    q -= 1
                best[q] = d
                idx[b, a, q] = j
                if count < k:
                    count += 1
    return idx


@njit(cache=True)
def nearest_to_points(points, pos, half, candidate, agents):
    """For each (b, n) aimed point of agent ``agents[n]``: the unit whose box is nearest to it among
    those ``candidate[b, agents[n]]`` allows (-1 if none)."""
    b_count, n, u_count = points.shape[0], agents.shape[0], candidate.shape[2]
    out = np.full((b_count, n), -1, np.int64)
    zero = np.float32(0.0)
    for b in range(b_count):
        for a in range(n):
            x, y = points[b, a, 0], points[b, a, 1]
            best = _F32_INF
            for j in range(u_count):
                if not candidate[b, agents[a], j]:
                    continue
                gx = max(abs(pos[b, j, 0] - x) - half[j, 0], zero)
                gy = max(abs(pos[b, j, 1] - y) - half[j, 1], zero)
                d = np.sqrt(gx * gx + gy * gy)
                if d < best:
                    best = d
                    out[b, a] = j
    return out


@njit(cache=True)
def _nearest_into(centre, alive, b, me, group, exclude_self, k, idx, best):
    """The k nearest living members of ``group`` to unit ``me`` into ``idx`` (closest first, -1 pad)."""
    count = 0
    for m in range(group.shape[0]):
        j = group[m]
        if (exclude_self and j == me) or not alive[b, j]:
            continue
        d = centre[b, me, j]
        if count == k and not d < best[k - 1]:
            continue
        q = count if count < k else k - 1
        while q > 0 and best[q - 1] > d:
            best[q] = best[q - 1]
            idx[q] = idx[q - 1]
            q -= 1
        best[q] = d
        idx[q] = j
        if count < k:
            count += 1
    for q in range(count, k):
        idx[q] = -1


@njit(cache=True)
def _write_neighbours(row, col, idx, b, me, dx, dy, centre, feats, scale):
    width = 4 + feats.shape[2]
    for s in range(idx.shape[0]):
        c = col + s * width
        j = idx[s]
        if j < 0:
            for f in range(width):
                row[c + f] = 0
            continue
        row[c] = 1
        row[c + 1] = dx[b, me, j] / scale
        row[c + 2] = dy[b, me, j] / scale
        row[c + 3] = centre[b, me, j] / scale
        for f in range(feats.shape[2]):
            row[c + 4 + f] = feats[b, j, f]


@njit(cache=True)
def observe(obs, feats, pos, size, alive, busy, max_range, speed, health, units, others, dx, dy, centre,
            k_allies, k_enemies, time_fraction, scale):
    """Every agent's observation row, in the layout of ``observations.feature_names``: the own
    block, the k nearest living allies and enemies, and the team's summary; zeros for the dead."""
    b_count, n = obs.shape[0], units.shape[0]
    f_count = feats.shape[2]
    m = others.shape[0]
    width = 4 + f_count
    summary_col = 6 + f_count + (k_allies + k_enemies) * width
    ally_idx = np.empty(max(k_allies, 1), np.int64)
    enemy_idx = np.empty(max(k_enemies, 1), np.int64)
    best = np.empty(max(k_allies, k_enemies, 1), np.float32)
    for b in range(b_count):
        ours_alive, ours_health, theirs_alive, theirs_health = 0.0, 0.0, 0.0, 0.0
        for a in range(n):
            ours_alive += alive[b, units[a]]
            ours_health += health[b, units[a]]
        for e in range(m):
            theirs_alive += alive[b, others[e]]
            theirs_health += health[b, others[e]]
        for a in range(n):
            u = units[a]
            row = obs[b, a]
            if not alive[b, u]:
                row[:] = 0
                continue
            row[0] = 1
            row[1] = feats[b, u, 0]
            row[2] = feats[b, u, 1]
            row[3] = feats[b, u, 2]
            row[4] = pos[b, u, 0] / size[0]
            row[5] = pos[b, u, 1] / size[1]
            row[6] = feats[b, u, 3]
            row[7] = feats[b, u, 4]
            row[8] = 1.0 if busy[b, u] > 0 else 0.0
            row[9] = max_range[b, a] / scale
            row[10] = speed[b, a] / 8.0
            for f in range(5, f_count):
                row[6 + f] = feats[b, u, f]
            col = 6 + f_count
            _nearest_into(centre, alive, b, u, units, True, k_allies, ally_idx[:k_allies], best)
            _write_neighbours(row, col, ally_idx[:k_allies], b, u, dx, dy, centre, feats, scale)
            col += k_allies * width
            _nearest_into(centre, alive, b, u, others, False, k_enemies, enemy_idx[:k_enemies], best)
            _write_neighbours(row, col, enemy_idx[:k_enemies], b, u, dx, dy, centre, feats, scale)
            row[summary_col] = ours_alive / max(n, 1)
            row[summary_col + 1] = theirs_alive / max(m, 1)
            row[summary_col + 2] = ours_health / max(n, 1)
            row[summary_col + 3] = theirs_health / max(m, 1)
            row[summary_col + 4] = time_fraction[b]


@njit(cache=True)
def acquire(edge, attackable, need, reach, mode, max_range, min_range):
    """For each unit with ``need``: the closest attackable enemy within max(``reach``, weapon range)
    and not inside the weapon's minimum range, else -1. Others get -1 too (the caller keeps theirs)."""
    b_count, u_count = need.shape
    out = np.full((b_count, u_count), -1, np.int16)
    for b in range(b_count):
        for i in range(u_count):
            if not need[b, i]:
                continue
            m = mode[b, i]
            best = _F32_INF
            for j in range(u_count):
                if not attackable[b, i, j]:
                    continue
                d = edge[b, i, j]
                if d > max(reach[b, i], max_range[m, i, j]) or d < min_range[m, i, j]:
                    continue
                if d < best:
                    best = d
                    out[b, i] = j
    return out


@njit(cache=True)
def move_toward(pos, goal, speed, going, low, high):
    """Move each ``going`` unit up to ``speed`` px toward its goal, inside the map; returns the
    distance each unit had to its goal before the move."""
    b_count, u_count = going.shape
    dist = np.empty((b_count, u_count), np.float32)
    for b in range(b_count):
        for i in range(u_count):
            vx = goal[b, i, 0] - pos[b, i, 0]
            vy = goal[b, i, 1] - pos[b, i, 1]
            d = np.sqrt(vx * vx + vy * vy)
            dist[b, i] = d
            if going[b, i] and d > 0:
                scale = min(speed[b, i], d) / max(d, np.float32(1e-6))
                pos[b, i, 0] = min(max(pos[b, i, 0] + vx * scale, low[i, 0]), high[i, 0])
                pos[b, i, 1] = min(max(pos[b, i, 1] + vy * scale, low[i, 1]), high[i, 1])
    return dist


@njit(cache=True)
def builtin_ai(mine, foe, target, attacker, since_hit, order, attackable, edge, centre, mode, max_range, pos,
               react_frames, help_radius, guard, advance_orders, attack_code, attack_move_code):
    """The game's unit AI for one side (see ``combat.policies.builtin``): returns the order (-1 to
    keep the current one), the target and the point for every unit."""
    b_count, u_count = mine.shape
    new_order = np.full((b_count, u_count), -1, np.int8)
    new_target = np.full((b_count, u_count), -1, np.int16)
    point = pos.copy()
    hit_now = np.zeros(u_count, np.bool_)
    for b in range(b_count):
        for i in range(u_count):
            a = attacker[b, i]
            hit_now[i] = mine[b, i] and since_hit[b, i] <= react_frames and a >= 0 and attackable[b, i, a]
        for i in range(u_count):
            if not mine[b, i]:
                continue
            m = mode[b, i]
            t = target[b, i]
            target_ok = t >= 0 and attackable[b, i, t]
            in_range = target_ok and edge[b, i, t] <= max_range[m, i, t]
            # the nearest enemy on the map, where an attack-move heads
            best = np.float32(np.inf)
            nearest = -1
            busy_nearby = False
            for j in range(u_count):
                if attackable[b, i, j] and edge[b, i, j] <= max_range[m, i, j]:
                    busy_nearby = True
                if foe[b, j] and centre[b, i, j] < best:
                    best = centre[b, i, j]
                    nearest = j
            if nearest >= 0:
                point[b, i, 0] = pos[b, nearest, 0]
                point[b, i, 1] = pos[b, nearest, 1]
            if hit_now[i] and not in_range:  # turn on the attacker
                new_order[b, i] = attack_code
                new_target[b, i] = attacker[b, i]
                continue
            if not target_ok and not busy_nearby:  # answer the first nearby ally's call for help
                for v in range(u_count):
                    if hit_now[v] and centre[b, i, v] <= help_radius:
                        h = attacker[b, v]
                        if attackable[b, i, h]:
                            new_order[b, i] = attack_code
                            new_target[b, i] = h
                        break
                if new_order[b, i] == attack_code:
                    continue
            if not target_ok and not guard and advance_orders[order[b, i] + 1]:
                new_order[b, i] = attack_move_code
    return new_order, new_target, point


@njit(cache=True)
def update_targets(order, target, edge, attackable, mode, max_range, min_range, acquire_range, frame,
                   scan_phase, scan_frames, codes):
    """Targets for one frame (see ``Combat._update_targets``), in place on ``order`` and ``target``;
    returns which units have a live target and which have it within weapon range.

    ``codes`` = (IDLE, ATTACK, ATTACK_MOVE, HOLD)."""
    idle, attack, attack_move, hold = codes[0], codes[1], codes[2], codes[3]
    b_count, u_count = order.shape
    has = np.zeros((b_count, u_count), np.bool_)
    in_range = np.zeros((b_count, u_count), np.bool_)
    for b in range(b_count):
        for i in range(u_count):
            o = order[b, i]
            t = target[b, i]
            m = mode[b, i]
            auto = o == idle or o == attack_move or o == hold
            valid = t >= 0 and attackable[b, i, t]
            if valid and o == hold and edge[b, i, t] > max_range[m, i, t]:
                valid = False  # a holding unit lets go of what left its range
            if valid and auto and edge[b, i, t] < min_range[m, i, t]:
                valid = False  # nor keeps an automatic target inside its minimum range
            if o == attack and not valid:  # the ordered target is gone: the unit stands idle
                order[b, i] = idle
                target[b, i] = -1
                continue
            if auto and not valid and (o != idle or (frame[b] + scan_phase[b, i]) % scan_frames == 0):
                reach = np.float32(0.0) if o == hold else acquire_range[m, i]
                best = np.float32(np.inf)
                t = -1
                for j in range(u_count):
                    if not attackable[b, i, j]:
                        continue
                    d = edge[b, i, j]
                    if d > max(reach, max_range[m, i, j]) or d < min_range[m, i, j]:
                        continue
                    if d < best:
                        best = d
                        t = j
                target[b, i] = t
                valid = t >= 0
            if (auto or o == attack) and valid:
                has[b, i] = True
                d = edge[b, i, t]
                in_range[b, i] = min_range[m, i, t] <= d <= max_range[m, i, t]
    return has, in_range
