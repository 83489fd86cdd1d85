"""The two hot loops of a step, compiled with numba: the optimal assignment and the grid raster.

Profiling the NumPy step at B = 1024, n = 15 (docs/benchmarks.md) put ~85 % of its time in
rasterising the grids and most of the rest in calling scipy's solver once per environment. Both
are loops over small, independent problems, which NumPy can only express as many tiny calls or
as scatters into a 35 MB array; compiled, each is one pass. No fastmath: results are IEEE-exact
and identical from run to run (the world's bit-for-bit determinism rests on it). Threads only
when asked (`set_threads`): the machines this runs on are shared, and one environment's work
never depends on another's, so threads change the speed and nothing else.
"""

from __future__ import annotations

import math
from typing import Literal, TypedDict

import numba
import numpy as np
from numba import njit, prange


class _JitOptions(TypedDict):
    cache: bool
    nogil: bool
    fastmath: bool
    error_model: Literal["python", "numpy"]


_JIT: _JitOptions = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}

_threads = 1


def set_threads(count: int) -> None:
    """Share a step's environments among `count` of numba's threads (1, the default: none), for
    this process, as torch.set_num_threads does for torch. The observation and the assignment
    then run their environments in parallel; every environment writes only its own rows, in the
    serial kernel's order, so the results are bit for bit the same with any count. Workers keep
    one: they share the machine with other runs (docs/decisions.md)."""
    global _threads
    if count < 1:
        raise ValueError(f"threads must be at least 1, got {count}")
    if count > 1:
        numba.set_num_threads(min(count, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]
    _threads = count


# Below this many environments the threads cost more than they share (bench-sim: N = 50 at
# B = 1 ran at 100k agent-steps/s on two threads against 155k on one), so small batches stay serial.
THREADED_MIN_BATCH = 16


def threads() -> int:
    return _threads


def threaded(batch: int) -> bool:
    """Whether a batch of this many environments runs on the threaded kernels."""
    return _threads > 1 and batch >= THREADED_MIN_BATCH


@njit(**_JIT)
def _nearest_is_optimal(cost: np.ndarray, col4row: np.ndarray) -> bool:
    """Whether every row has a unique cheapest column and these columns are all different.

    Then that permutation is the only optimum (any other pays more in some row and less in
    none), so it is what scipy returns; agents settled near their slots take this exit.
    """
    n = cost.shape[0]
    taken = np.zeros(n, np.bool_)
    for i in range(n):
        best = 0
        for j in range(1, n):
            if cost[i, j] < cost[i, best]:
                best = j
        for j in range(n):
            if j != best and cost[i, j] == cost[i, best]:
                return False
        if taken[best]:
            return False
        taken[best] = True
        col4row[i] = best
    return True


@njit(**_JIT)
def _lsap_one(cost: np.ndarray, col4row: np.ndarray) -> None:
    """Optimal assignment of one square cost matrix: the shortest augmenting path method of
    Crouse (2016), as scipy.optimize.linear_sum_assignment runs it, with the same order of visits
    and tie-breaking so that even tied problems get scipy's answer."""
    n = cost.shape[0]
    if _nearest_is_optimal(cost, col4row):
        return
    shift = cost.min()  # scipy works on cost - min(cost); so do we, for the same rounding
    u = np.zeros(n)
    v = np.zeros(n)
    spc = np.empty(n)  # shortest path cost to each column
    path = np.full(n, -1, np.int64)
    row4col = np.full(n, -1, np.int64)
    col4row[:] = -1
    remaining = np.empty(n, np.int64)
    in_sr = np.zeros(n, np.bool_)
    in_sc = np.zeros(n, np.bool_)
    for cur in range(n):
        for it in range(n):
            remaining[it] = n - it - 1
        in_sr[:] = False
        in_sc[:] = False
        spc[:] = np.inf
        left = n
        min_val = 0.0
        i = cur
        sink = -1
        while sink == -1:
            in_sr[i] = True
            lowest = np.inf
            index = -1
            for it in range(left):
                j = remaining[it]
                r = min_val + (cost[i, j] - shift) - u[i] - v[j]
                if r < spc[j]:
                    path[j] = i
                    spc[j] = r
                if spc[j] < lowest or (spc[j] == lowest and row4col[j] == -1):
                    lowest = spc[j]
                    index = it
            min_val = lowest
            j = remaining[index]
            if row4col[j] == -1:
                sink = j
            else:
                i = row4col[j]
            in_sc[j] = True
            left -= 1
            remaining[index] = remaining[left]
        u[cur] += min_val
        for r_ in range(n):
            if in_sr[r_] and r_ != cur:
                u[r_] += min_val - spc[col4row[r_]]
        for c in range(n):
            if in_sc[c]:
                v[c] -= min_val - spc[c]
        j = sink
        while True:
            i = path[j]
            row4col[j] = i
            nxt = col4row[i]
            col4row[i] = j
            j = nxt
            if i == cur:
                break


@njit(**_JIT)
def _match_env(
    b: int, pos: np.ndarray, slot_pos: np.ndarray, dist: np.ndarray, col: np.ndarray
) -> None:
    n = pos.shape[1]
    cost = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            dx = pos[b, i, 0] - slot_pos[b, j, 0]
            dy = pos[b, i, 1] - slot_pos[b, j, 1]
            cost[i, j] = math.sqrt(dx * dx + dy * dy)
    _lsap_one(cost, col[b])
    for i in range(n):
        dist[b, i] = cost[i, col[b, i]]


@njit(**_JIT)
def match(pos: np.ndarray, slot_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Euclidean cost of every agent-slot pair, then the optimal assignment, per environment.

    Returns (matched distance (B, n), slot index (B, n)); the cost matrix of one environment at a
    time is all the memory it needs.
    """
    batch, n = pos.shape[0], pos.shape[1]
    dist = np.empty((batch, n))
    col = np.empty((batch, n), np.int64)
    for b in range(batch):
        _match_env(b, pos, slot_pos, dist, col)
    return dist, col


@njit(parallel=True, **_JIT)
def match_threads(pos: np.ndarray, slot_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`match` with the environments shared among numba's threads (sim.set_threads)."""
    batch, n = pos.shape[0], pos.shape[1]
    dist = np.empty((batch, n))
    col = np.empty((batch, n), np.int64)
    for b in prange(batch):
        _match_env(b, pos, slot_pos, dist, col)
    return dist, col


@njit(inline="always", **_JIT)
def _splat(
    grid: np.ndarray, b: int, i: int, ch: int, rx: float, ry: float, cell: float, centre: float
) -> None:
    """Bilinear splat of one point (rx, ry metres from agent i) into channel ch of its grid."""
    g = grid.shape[3]
    ux = rx / cell + centre
    uy = ry / cell + centre
    lx = math.floor(ux)
    ly = math.floor(uy)
    fx = np.float32(ux - lx)
    fy = np.float32(uy - ly)
    x0 = int(lx)
    y0 = int(ly)
    one = np.float32(1.0)
    for dy in range(2):
        y = y0 + dy
        if y < 0 or y >= g:
            continue
        wy = fy if dy else one - fy
        for dx in range(2):
            x = x0 + dx
            if x < 0 or x >= g:
                continue
            wx = fx if dx else one - fx
            grid[b, i, ch, y, x] += wx * wy


@njit(**_JIT)
def _observe_env(
    b: int,
    pos: np.ndarray,  # (B, n, 2)
    slot_pos: np.ndarray,  # (B, n, 2)
    landmarks: np.ndarray,  # (B, m, 2)
    solids: np.ndarray,  # (B, S, 2)
    last_move: np.ndarray,  # (B, n, 2) action vectors of the last actions
    time_frac: np.ndarray,  # (B,) t / episode cap
    offs_fine: np.ndarray,  # (G,) cell-centre offsets, metres
    offs_coarse: np.ndarray,  # (G,)
    fine: float,
    coarse: float,
    detection: float,
    communication: float,
    solid_radius: float,
    half: float,
    agent_radius: float,
    ring_radius: float,
    grid: np.ndarray,  # (B, n, C, G, G) float32, any contents on entry
    vec: np.ndarray,  # (B, n, V) float32
    adj: np.ndarray,  # (B, n, n) bool
) -> None:
    """Environment b's part of `observe`."""
    n = pos.shape[1]
    m, n_solid, g = landmarks.shape[1], solids.shape[1], offs_fine.shape[0]
    centre = (g - 1) / 2
    det2 = detection**2
    comm2 = communication**2
    rim = solid_radius + fine / 2
    for i in range(n):
        px, py = pos[b, i, 0], pos[b, i, 1]
        # Every cell is written here, so the caller need not clear a reused grid.
        for ch in (0, 1, 3, 4, 5):
            for y in range(g):
                for x in range(g):
                    grid[b, i, ch, y, x] = 0.0
        # 0: other agents within detection radius; adjacency within communication radius
        neighbours = 0
        for j in range(n):
            rx = pos[b, j, 0] - px
            ry = pos[b, j, 1] - py
            d2 = rx * rx + ry * ry
            near = d2 <= comm2
            adj[b, i, j] = near
            neighbours += near
            if j != i and d2 <= det2:
                _splat(grid, b, i, 0, rx, ry, fine, centre)
        # 3: slots within detection radius (fine); 5: every slot (coarse)
        best_s, best_d2 = 0, np.inf
        for s in range(n):
            rx = slot_pos[b, s, 0] - px
            ry = slot_pos[b, s, 1] - py
            d2 = rx * rx + ry * ry
            if d2 < best_d2:
                best_s, best_d2 = s, d2
            if d2 <= det2:
                _splat(grid, b, i, 3, rx, ry, fine, centre)
            _splat(grid, b, i, 5, rx, ry, coarse, centre)
        # 4: landmark centres (coarse)
        best_l, best_d = 0, np.inf
        for lm in range(m):
            rx = landmarks[b, lm, 0] - px
            ry = landmarks[b, lm, 1] - py
            d = math.sqrt(rx * rx + ry * ry)
            if d < best_d:
                best_l, best_d = lm, d
            _splat(grid, b, i, 4, rx, ry, coarse, centre)
        for ch in (0, 3, 4, 5):
            for y in range(g):
                for x in range(g):
                    if grid[b, i, ch, y, x] > 1.0:
                        grid[b, i, ch, y, x] = 1.0
        # 2 and 6: cells whose centre lies outside the map (a row out, or a column out); the
        # columns out as bits, so that no scratch array is shared between threads
        fine_x, coarse_x = 0, 0
        for x in range(g):
            fine_x |= (abs(px + offs_fine[x]) > half) << x
            coarse_x |= (abs(px + offs_coarse[x]) > half) << x
        for y in range(g):
            fine_y = abs(py + offs_fine[y]) > half
            coarse_y = abs(py + offs_coarse[y]) > half
            for x in range(g):
                grid[b, i, 2, y, x] = 1.0 if fine_y or (fine_x >> x) & 1 else 0.0
                grid[b, i, 6, y, x] = 1.0 if coarse_y or (coarse_x >> x) & 1 else 0.0
        # 1: solid disks, 1 inside, falling to 0 over one fine cell at the rim
        for s in range(n_solid):
            rx = solids[b, s, 0] - px
            ry = solids[b, s, 1] - py
            if math.sqrt(rx * rx + ry * ry) > detection + solid_radius:
                continue
            for y in range(g):
                ddy = offs_fine[y] - ry
                if abs(ddy) >= rim:
                    continue
                for x in range(g):
                    ddx = offs_fine[x] - rx
                    if abs(ddx) >= rim:
                        continue
                    cover = (rim - math.sqrt(ddy * ddy + ddx * ddx)) / fine
                    if cover > 1.0:
                        cover = 1.0
                    if cover > grid[b, i, 1, y, x]:
                        grid[b, i, 1, y, x] = cover
        v = vec[b, i]
        v[0] = last_move[b, i, 0]
        v[1] = last_move[b, i, 1]
        v[2] = landmarks[b, best_l, 0] - px
        v[3] = landmarks[b, best_l, 1] - py
        v[4] = best_d - ring_radius
        v[5] = ring_radius
        v[6] = slot_pos[b, best_s, 0] - px
        v[7] = slot_pos[b, best_s, 1] - py
        v[8] = min(half - px - agent_radius, detection) / detection
        v[9] = min(half + px - agent_radius, detection) / detection
        v[10] = min(half - py - agent_radius, detection) / detection
        v[11] = min(half + py - agent_radius, detection) / detection
        v[12] = time_frac[b]
        v[13] = (neighbours - 1) / 10.0


@njit(**_JIT)
def observe(
    pos: np.ndarray,  # (B, n, 2)
    slot_pos: np.ndarray,  # (B, n, 2)
    landmarks: np.ndarray,  # (B, m, 2)
    solids: np.ndarray,  # (B, S, 2)
    last_move: np.ndarray,  # (B, n, 2) action vectors of the last actions
    time_frac: np.ndarray,  # (B,) t / episode cap
    offs_fine: np.ndarray,  # (G,) cell-centre offsets, metres
    offs_coarse: np.ndarray,  # (G,)
    fine: float,
    coarse: float,
    detection: float,
    communication: float,
    solid_radius: float,
    half: float,
    agent_radius: float,
    ring_radius: float,
    grid: np.ndarray,  # (B, n, C, G, G) float32, any contents on entry
    vec: np.ndarray,  # (B, n, V) float32
    adj: np.ndarray,  # (B, n, n) bool
) -> None:
    """Fill grid, vector and adjacency of every agent (layout in sim/observation.py).

    The caller allocates (np.empty, or arrays of an earlier observation): an array allocated
    inside numba is memset first, which measured ten times slower for the 35 MB grid of
    B = 1024, n = 15 than letting these writes be the first touch."""
    for b in range(pos.shape[0]):
        _observe_env(
            b,
            pos,
            slot_pos,
            landmarks,
            solids,
            last_move,
            time_frac,
            offs_fine,
            offs_coarse,
            fine,
            coarse,
            detection,
            communication,
            solid_radius,
            half,
            agent_radius,
            ring_radius,
            grid,
            vec,
            adj,
        )


@njit(parallel=True, **_JIT)
def observe_threads(
    pos: np.ndarray,  # (B, n, 2)
    slot_pos: np.ndarray,  # (B, n, 2)
    landmarks: np.ndarray,  # (B, m, 2)
    solids: np.ndarray,  # (B, S, 2)
    last_move: np.ndarray,  # (B, n, 2) action vectors of the last actions
    time_frac: np.ndarray,  # (B,) t / episode cap
    offs_fine: np.ndarray,  # (G,) cell-centre offsets, metres
    offs_coarse: np.ndarray,  # (G,)
    fine: float,
    coarse: float,
    detection: float,
    communication: float,
    solid_radius: float,
    half: float,
    agent_radius: float,
    ring_radius: float,
    grid: np.ndarray,  # (B, n, C, G, G) float32, any contents on entry
    vec: np.ndarray,  # (B, n, V) float32
    adj: np.ndarray,  # (B, n, n) bool
) -> None:
    """`observe` with the environments shared among numba's threads (sim.set_threads): each
    writes only its own rows, in the same order, so the arrays are the serial kernel's bit for
    bit."""
    for b in prange(pos.shape[0]):
        _observe_env(
            b,
            pos,
            slot_pos,
            landmarks,
            solids,
            last_move,
            time_frac,
            offs_fine,
            offs_coarse,
            fine,
            coarse,
            detection,
            communication,
            solid_radius,
            half,
            agent_radius,
            ring_radius,
            grid,
            vec,
            adj,
        )


@njit(**_JIT)
def contacts(pos: np.ndarray, reach: float) -> np.ndarray:
    """(B, n) agents closer than `reach` to another agent."""
    batch, n = pos.shape[0], pos.shape[1]
    reach2 = reach * reach
    out = np.zeros((batch, n), np.bool_)
    for b in range(batch):
        for i in range(n):
            for j in range(i + 1, n):
                rx = pos[b, i, 0] - pos[b, j, 0]
                ry = pos[b, i, 1] - pos[b, j, 1]
                if rx * rx + ry * ry < reach2:
                    out[b, i] = True
                    out[b, j] = True
    return out


@njit(**_JIT)
def move(
    pos: np.ndarray, moves: np.ndarray, disks: np.ndarray, lim: float, reach: float
) -> tuple[np.ndarray, np.ndarray]:
    """Positions after the moves: clipped to the walls, pushed out of the disks to their
    surface, clipped again (or, where that leaves it inside a disk, kept where it was); and who
    touched a disk. The arithmetic is that of the NumPy version this replaced, in its order, so
    trajectories are bit for bit the same."""
    batch, n, n_disk = pos.shape[0], pos.shape[1], disks.shape[1]
    out = np.empty((batch, n, 2))
    touching = np.zeros((batch, n), np.bool_)
    for b in range(batch):
        for i in range(n):
            x = min(max(pos[b, i, 0] + moves[b, i, 0], -lim), lim)
            y = min(max(pos[b, i, 1] + moves[b, i, 1], -lim), lim)
            if n_disk:
                push_x = push_y = 0.0
                pushed = False
                for s in range(n_disk):
                    rx = x - disks[b, s, 0]
                    ry = y - disks[b, s, 1]
                    dist = math.sqrt(rx * rx + ry * ry)
                    tx = ty = 0.0
                    if dist < reach:
                        pushed = True
                        safe = max(dist, 1e-9)
                        tx = rx / safe * (reach - dist)
                        ty = ry / safe * (reach - dist)
                    # A sum that starts from its first term, as NumPy's does (0.0 + -0.0 is 0.0).
                    push_x = tx if s == 0 else push_x + tx
                    push_y = ty if s == 0 else push_y + ty
                    if dist < reach + 1e-6:
                        touching[b, i] = True
                x = min(max(x + push_x, -lim), lim)
                y = min(max(y + push_y, -lim), lim)
                # A push can fail: a move that lands on a centre has no direction to push along,
                # and a push out of one disk (or the wall clip after it) can end inside another.
                # Then the agent stays where it was, which was outside every disk. Without a push
                # the position is the clipped move, outside every disk by the loop above.
                for s in range(n_disk if pushed else 0):
                    rx = x - disks[b, s, 0]
                    ry = y - disks[b, s, 1]
                    if rx * rx + ry * ry < (reach - 1e-9) * (reach - 1e-9):
                        x = pos[b, i, 0]
                        y = pos[b, i, 1]
                        break
            out[b, i, 0] = x
            out[b, i, 1] = y
    return out, touching
