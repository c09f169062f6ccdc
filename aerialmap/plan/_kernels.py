"""Compiled (numba) inner loops of the grid planners.

Everything here works on *flat* row-major cell indices of a ``rows x cols`` grid and on plain numpy arrays, so
the Python classes in :mod:`aerialmap.plan.dstar_lite` and :mod:`aerialmap.plan.wavefront` only hold state and
check inputs. The grid graph is the 8-connected one of the planning contract: a move between neighbouring
cells ``a`` and ``b`` costs ``(cost[a] + cost[b]) / 2 * step`` with ``step`` the cell size (straight) or
``sqrt(2)`` times it (diagonal); cells of infinite cost are never entered.

The priority queue is a binary min-heap over three parallel arrays (first key, second key, cell) plus a
position index ``pos[cell]`` (``-1`` when the cell is not queued), so decrease-key, increase-key and removal
of an arbitrary cell are ``O(log n)``. Its scalar state (the number of entries) lives in a one-element array
so the compiled functions can change it in place. The long-running kernels release the GIL, so planning
sessions in different threads (the service) run in parallel.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

SQRT2 = math.sqrt(2.0)
INF = np.inf

# Neighbour offsets: 4 straight moves first, then the 4 diagonals.
DR = np.array([-1, 1, 0, 0, -1, -1, 1, 1], dtype=np.int64)
DC = np.array([0, 0, -1, 1, -1, 1, -1, 1], dtype=np.int64)


# ---------------------------------------------------------------------------------------------------- heap
@njit(cache=True)
def _less(a1, a2, b1, b2):
    return a1 < b1 or (a1 == b1 and a2 < b2)


@njit(cache=True)
def _sift_up(hk1, hk2, hnode, pos, i):
    k1 = hk1[i]
    k2 = hk2[i]
    node = hnode[i]
    while i > 0:
        parent = (i - 1) >> 1
        if _less(k1, k2, hk1[parent], hk2[parent]):
            hk1[i] = hk1[parent]
            hk2[i] = hk2[parent]
            hnode[i] = hnode[parent]
            pos[hnode[i]] = i
            i = parent
        else:
            break
    hk1[i] = k1
    hk2[i] = k2
    hnode[i] = node
    pos[node] = i


@njit(cache=True)
def _sift_down(hk1, hk2, hnode, pos, size, i):
    k1 = hk1[i]
    k2 = hk2[i]
    node = hnode[i]
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        right = child + 1
        if right < size and _less(hk1[right], hk2[right], hk1[child], hk2[child]):
            child = right
        if _less(hk1[child], hk2[child], k1, k2):
            hk1[i] = hk1[child]
            hk2[i] = hk2[child]
            hnode[i] = hnode[child]
            pos[hnode[i]] = i
            i = child
        else:
            break
    hk1[i] = k1
    hk2[i] = k2
    hnode[i] = node
    pos[node] = i


@njit(cache=True)
def heap_push_or_update(hk1, hk2, hnode, pos, hsize, node, k1, k2):
    """Insert ``node`` with key ``(k1, k2)``, or move it to that key if it is queued already."""
    i = pos[node]
    if i < 0:
        i = hsize[0]
        hsize[0] = i + 1
        hk1[i] = k1
        hk2[i] = k2
        hnode[i] = node
        pos[node] = i
        _sift_up(hk1, hk2, hnode, pos, i)
        return
    old1 = hk1[i]
    old2 = hk2[i]
    hk1[i] = k1
    hk2[i] = k2
    if _less(k1, k2, old1, old2):
        _sift_up(hk1, hk2, hnode, pos, i)
    else:
        _sift_down(hk1, hk2, hnode, pos, hsize[0], i)


@njit(cache=True)
def heap_remove(hk1, hk2, hnode, pos, hsize, node):
    """Remove ``node`` from the heap (no-op when it is not queued)."""
    i = pos[node]
    if i < 0:
        return
    pos[node] = -1
    last = hsize[0] - 1
    hsize[0] = last
    if i == last:
        return
    old1 = hk1[i]
    old2 = hk2[i]
    hk1[i] = hk1[last]
    hk2[i] = hk2[last]
    hnode[i] = hnode[last]
    pos[hnode[i]] = i
    if _less(hk1[i], hk2[i], old1, old2):
        _sift_up(hk1, hk2, hnode, pos, i)
    else:
        _sift_down(hk1, hk2, hnode, pos, last, i)


@njit(cache=True)
def heapify(hk1, hk2, hnode, pos, size):
    """Restore the heap order of the first ``size`` entries (Floyd's bottom-up construction)."""
    for i in range(size):
        pos[hnode[i]] = i
    for i in range((size >> 1) - 1, -1, -1):
        _sift_down(hk1, hk2, hnode, pos, size, i)


# ---------------------------------------------------------------------------------------------------- graph
@njit(cache=True)
def octile(a, b, cols):
    """Octile distance in cells between flat cells ``a`` and ``b`` (the 8-connected metric)."""
    dr = abs(a // cols - b // cols)
    dc = abs(a % cols - b % cols)
    if dr < dc:
        return (dc - dr) + SQRT2 * dr
    return (dr - dc) + SQRT2 * dc


@njit(cache=True)
def recompute_rhs(cost, rows, cols, cell, g, u):
    """``min`` over the neighbours ``s`` of ``u`` of ``c(u, s) + g(s)`` (``inf`` if ``u`` is impassable)."""
    cu = cost[u]
    best = INF
    if cu == INF:
        return best
    r = u // cols
    c = u % cols
    for k in range(8):
        rr = r + DR[k]
        cc = c + DC[k]
        if rr < 0 or rr >= rows or cc < 0 or cc >= cols:
            continue
        v = rr * cols + cc
        gv = g[v]
        cv = cost[v]
        if gv == INF or cv == INF:
            continue
        step = cell if k < 4 else SQRT2 * cell
        val = (cu + cv) * 0.5 * step + gv
        if val < best:
            best = val
    return best


@njit(cache=True)
def _update_vertex(g, rhs, hk1, hk2, hnode, pos, hsize, u, start, cols, hscale, km):
    gu = g[u]
    ru = rhs[u]
    if gu != ru:
        m = gu if gu < ru else ru
        heap_push_or_update(hk1, hk2, hnode, pos, hsize, u, m + hscale * octile(start, u, cols) + km, m)
    elif pos[u] >= 0:
        heap_remove(hk1, hk2, hnode, pos, hsize, u)


@njit(cache=True)
def update_vertex(g, rhs, hk1, hk2, hnode, pos, hsize, u, start, cols, hscale, km):
    """D* Lite ``UpdateVertex``: queue ``u`` with its key if it is inconsistent, else dequeue it."""
    _update_vertex(g, rhs, hk1, hk2, hnode, pos, hsize, u, start, cols, hscale, km)


@njit(cache=True, nogil=True)
def compute_shortest_path(cost, rows, cols, cell, hscale, km, g, rhs, hk1, hk2, hnode, pos, hsize, start,
                          goal):
    """D* Lite ``ComputeShortestPath`` (optimised version of Koenig and Likhachev 2002, figure 4).

    The search runs from the goal towards ``start`` and stops as soon as ``start`` is locally consistent and
    no queued key is smaller than its key. Returns the number of cells expanded.
    """
    expanded = 0
    while True:
        gs = g[start]
        rs = rhs[start]
        ms = gs if gs < rs else rs
        ks1 = ms + km
        ks2 = ms
        if hsize[0] == 0:
            break
        top1 = hk1[0]
        top2 = hk2[0]
        if not (_less(top1, top2, ks1, ks2) or rs != gs):
            break
        u = hnode[0]
        gu = g[u]
        ru = rhs[u]
        mu = gu if gu < ru else ru
        new1 = mu + hscale * octile(start, u, cols) + km
        new2 = mu
        if _less(top1, top2, new1, new2):
            heap_push_or_update(hk1, hk2, hnode, pos, hsize, u, new1, new2)
            continue
        expanded += 1
        r = u // cols
        c = u % cols
        cu = cost[u]
        if gu > ru:
            # Over-consistent: settle u and relax its neighbours (edges are symmetric: Pred = Succ).
            g[u] = ru
            heap_remove(hk1, hk2, hnode, pos, hsize, u)
            for k in range(8):
                rr = r + DR[k]
                cc = c + DC[k]
                if rr < 0 or rr >= rows or cc < 0 or cc >= cols:
                    continue
                s = rr * cols + cc
                cs = cost[s]
                if cs == INF or s == goal:
                    continue
                step = cell if k < 4 else SQRT2 * cell
                val = (cs + cu) * 0.5 * step + ru
                if val < rhs[s]:
                    rhs[s] = val
                    _update_vertex(g, rhs, hk1, hk2, hnode, pos, hsize, s, start, cols, hscale, km)
        else:
            # Under-consistent: raise g(u) to infinity and repair the neighbours that relied on it.
            g_old = gu
            g[u] = INF
            for k in range(8):
                rr = r + DR[k]
                cc = c + DC[k]
                if rr < 0 or rr >= rows or cc < 0 or cc >= cols:
                    continue
                s = rr * cols + cc
                cs = cost[s]
                if cs == INF or s == goal or cu == INF:
                    continue
                step = cell if k < 4 else SQRT2 * cell
                if rhs[s] == (cs + cu) * 0.5 * step + g_old:
                    rhs[s] = recompute_rhs(cost, rows, cols, cell, g, s)
                    _update_vertex(g, rhs, hk1, hk2, hnode, pos, hsize, s, start, cols, hscale, km)
            _update_vertex(g, rhs, hk1, hk2, hnode, pos, hsize, u, start, cols, hscale, km)
    return expanded


@njit(cache=True, nogil=True)
def apply_cell_changes(cost, rows, cols, cell, hscale, km, g, rhs, hk1, hk2, hnode, pos, hsize, start, goal,
                       cells, new_costs):
    """Set ``cost[cells] = new_costs`` and repair ``rhs`` of every cell whose edges changed.

    A changed cell changes all edges touching it, so the changed cells and their 8 neighbours get their
    ``rhs`` recomputed from scratch (which is always correct) and are re-queued if inconsistent.
    """
    n = cells.shape[0]
    for i in range(n):
        cost[cells[i]] = new_costs[i]
    for i in range(n):
        v = cells[i]
        r = v // cols
        c = v % cols
        for k in range(-1, 8):
            if k < 0:
                s = v
            else:
                rr = r + DR[k]
                cc = c + DC[k]
                if rr < 0 or rr >= rows or cc < 0 or cc >= cols:
                    continue
                s = rr * cols + cc
            if s != goal:
                rhs[s] = recompute_rhs(cost, rows, cols, cell, g, s)
            _update_vertex(g, rhs, hk1, hk2, hnode, pos, hsize, s, start, cols, hscale, km)


@njit(cache=True, nogil=True)
def rekey_all(g, rhs, hk1, hk2, hnode, pos, hsize, start, cols, hscale):
    """Recompute every queued key for a new heuristic scale (with ``km = 0``) and restore heap order."""
    size = hsize[0]
    for i in range(size):
        u = hnode[i]
        gu = g[u]
        ru = rhs[u]
        m = gu if gu < ru else ru
        hk1[i] = m + hscale * octile(start, u, cols)
        hk2[i] = m
    heapify(hk1, hk2, hnode, pos, size)


@njit(cache=True, nogil=True)
def descend(cost, rows, cols, cell, g, start, goal):
    """D* Lite path extraction: from ``start`` step to the neighbour minimising ``c(s, s') + g(s')``.

    Returns the flat cells from ``start`` to ``goal``, or an empty array if the walk gets stuck or loops.
    """
    n = rows * cols
    cap = 4 * (rows + cols) + 16
    if cap > n:
        cap = n
    out = np.empty(cap, dtype=np.int64)
    count = 0
    u = start
    out[count] = u
    count += 1
    while u != goal:
        r = u // cols
        c = u % cols
        cu = cost[u]
        best = INF
        best_v = -1
        for k in range(8):
            rr = r + DR[k]
            cc = c + DC[k]
            if rr < 0 or rr >= rows or cc < 0 or cc >= cols:
                continue
            v = rr * cols + cc
            cv = cost[v]
            if cv == INF or g[v] == INF:
                continue
            step = cell if k < 4 else SQRT2 * cell
            val = (cu + cv) * 0.5 * step + g[v]
            if val < best:
                best = val
                best_v = v
        if best_v < 0 or count >= n:
            return out[:0].copy()
        u = best_v
        if count == out.shape[0]:
            bigger = np.empty(min(n, 2 * out.shape[0]), dtype=np.int64)
            bigger[:count] = out[:count]
            out = bigger
        out[count] = u
        count += 1
    return out[:count].copy()


@njit(cache=True)
def path_cost_flat(cost, cols, cell, path):
    """Sum of the 8-connected move costs along consecutive flat cells of ``path`` (start to goal order)."""
    total = 0.0
    for i in range(path.shape[0] - 1):
        a = path[i]
        b = path[i + 1]
        diag = (a // cols != b // cols) and (a % cols != b % cols)
        step = SQRT2 * cell if diag else cell
        total += (cost[a] + cost[b]) * 0.5 * step
    return total


# -------------------------------------------------------------------------------------------------- wavefront
@njit(cache=True, nogil=True)
def wavefront_fill(cost, rows, cols, cell, goal, weighted):
    """4-connected wavefront (flood fill) from ``goal``; impassable cells stay at ``inf``.

    With ``weighted`` the wave value of a cell is the cheapest 4-connected cost to the goal (moves cost
    ``(cost[a] + cost[b]) / 2 * cell``); without it every passable cell costs the same and the value is the
    number of 4-connected steps times ``cell`` (the classic binary flood fill). ``hops`` holds the number of
    steps of the wave's path, used to break ties so the descent always strictly decreases.
    """
    n = rows * cols
    dist = np.full(n, INF)
    hops = np.full(n, -1, dtype=np.int64)
    hk1 = np.empty(n, dtype=np.float64)
    hk2 = np.empty(n, dtype=np.float64)
    hnode = np.empty(n, dtype=np.int64)
    pos = np.full(n, -1, dtype=np.int64)
    hsize = np.zeros(1, dtype=np.int64)
    done = np.zeros(n, dtype=np.bool_)
    if cost[goal] == INF:
        return dist, hops
    dist[goal] = 0.0
    hops[goal] = 0
    heap_push_or_update(hk1, hk2, hnode, pos, hsize, goal, 0.0, 0.0)
    while hsize[0] > 0:
        u = hnode[0]
        heap_remove(hk1, hk2, hnode, pos, hsize, u)
        done[u] = True
        r = u // cols
        c = u % cols
        for k in range(4):
            rr = r + DR[k]
            cc = c + DC[k]
            if rr < 0 or rr >= rows or cc < 0 or cc >= cols:
                continue
            v = rr * cols + cc
            if done[v] or cost[v] == INF:
                continue
            if weighted:
                nd = dist[u] + (cost[u] + cost[v]) * 0.5 * cell
            else:
                nd = dist[u] + cell
            nh = hops[u] + 1
            if nd < dist[v] or (nd == dist[v] and nh < hops[v]):
                dist[v] = nd
                hops[v] = nh
                heap_push_or_update(hk1, hk2, hnode, pos, hsize, v, nd, float(nh))
    return dist, hops


@njit(cache=True, nogil=True)
def wavefront_descend(rows, cols, dist, hops, start, goal):
    """Descend the wave from ``start`` to ``goal`` moving to the lowest of the 8 neighbours each step.

    The order is ``(dist, hops)``; the next cell must be strictly lower than the current one, so the walk
    always ends at the goal for a start the wave reached. Returns flat cells, empty if the start is unreached.
    """
    if dist[start] == INF:
        return np.empty(0, dtype=np.int64)
    out = np.empty(hops[start] + 1, dtype=np.int64)
    count = 0
    u = start
    out[count] = u
    count += 1
    while u != goal:
        r = u // cols
        c = u % cols
        best_d = dist[u]
        best_h = hops[u]
        best_v = -1
        for k in range(8):
            rr = r + DR[k]
            cc = c + DC[k]
            if rr < 0 or rr >= rows or cc < 0 or cc >= cols:
                continue
            v = rr * cols + cc
            if dist[v] == INF:
                continue
            if dist[v] < best_d or (dist[v] == best_d and hops[v] < best_h):
                best_d = dist[v]
                best_h = hops[v]
                best_v = v
        if best_v < 0:  # cannot happen for a reached start: its wave parent is lower
            return np.empty(0, dtype=np.int64)
        u = best_v
        out[count] = u
        count += 1
    return out[:count].copy()
