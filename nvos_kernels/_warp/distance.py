"""Warp distances to seeds (CPU and CUDA): exact separable EDT on rectilinear grids, and
shortest paths over the 6-connected grid by directional sweeps (the Taichi backend's algorithms).

Geodesic: the orders of ``nvos_kernels._sweeps``, as the Taichi backend (whose module docstring says why):
the serial work list on the CPU and the frontier on CUDA; for grids of 2³¹ voxels or more the raster sweeps
in the eight octant orders (one serial scan) and the line sweeps (one thread per grid line).

The algorithm of the Taichi backend (``nvos_kernels._taichi.distance``): one thread per grid line
per axis runs the Felzenszwalb–Huttenlocher lower envelope of the parabolas
``q -> (c - c_q)² + f(q)`` at the line's actual coordinates ``c_q`` (any sorted, irregular
spacing), with intersections in float64 in the well-conditioned form
``s = (f_q - f_p) / (2 (c_q - c_p)) + (c_q + c_p) / 2``. Scratch per axis: the envelope's vertex
indices (int32) and breakpoints (float64) per line, plus two float32 buffers of squared distance.
"""

from __future__ import annotations

import torch
import warp as wp

from .._sweeps import LINE_SWEEPS, OCTANTS, Frontier, passes, sweep_order, worklist_start
from . import common

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _seed_init(seeds: wp.array3d(dtype=wp.uint8), f: wp.array3d(dtype=wp.float32)):
    k, j, i = wp.tid()
    f[k, j, i] = wp.where(seeds[k, j, i] != wp.uint8(0), 0.0, wp.inf)


@wp.func
def at(axis: int, line: int, p: int, ny: int, nx: int) -> wp.vec3i:
    """Voxel (k, j, i) of position ``p`` on grid line ``line`` along ``axis``."""
    r = wp.vec3i(line // ny, line % ny, p)
    if axis == 0:
        r = wp.vec3i(p, line // nx, line % nx)
    elif axis == 1:
        r = wp.vec3i(line // nx, p, line % nx)
    return r


@wp.func
def get(f: wp.array3d(dtype=wp.float32), q: wp.vec3i) -> wp.float64:
    return wp.float64(f[q[0], q[1], q[2]])


@wp.kernel
def _envelope(
    fin: wp.array3d(dtype=wp.float32),
    fout: wp.array3d(dtype=wp.float32),
    c: wp.array(dtype=wp.float64),
    v: wp.array2d(dtype=wp.int32),
    zb: wp.array2d(dtype=wp.float64),
    axis: int,
):
    line = wp.tid()
    ny = fin.shape[1]
    nx = fin.shape[2]
    n = c.shape[0]
    inf = wp.float64(wp.inf)
    top = int(-1)  # noqa: UP018 - Warp: dynamic variable; index of the envelope's last parabola
    for q in range(n):
        fq = get(fin, at(axis, line, q, ny, nx))
        if fq < inf:
            cq = c[q]
            if top < 0:
                top = 0
                v[line, 0] = q
                zb[line, 0] = -inf
                zb[line, 1] = inf
            else:
                s = wp.float64(0.0)
                while True:
                    p = v[line, top]
                    fp = get(fin, at(axis, line, p, ny, nx))
                    cp = c[p]
                    s = (fq - fp) / (wp.float64(2.0) * (cq - cp)) + wp.float64(0.5) * (cq + cp)
                    if s <= zb[line, top] and top > 0:
                        top -= 1
                    else:
                        break
                if s <= zb[line, top]:  # top == 0 and the new parabola hides it
                    v[line, 0] = q
                else:
                    top += 1
                    v[line, top] = q
                    zb[line, top] = s
                zb[line, top + 1] = inf
    if top < 0:
        for q in range(n):
            iq = at(axis, line, q, ny, nx)
            fout[iq[0], iq[1], iq[2]] = wp.inf
    else:
        seg = int(0)  # noqa: UP018 - Warp needs a dynamic variable to mutate in a loop
        for q in range(n):
            cq = c[q]
            while zb[line, seg + 1] < cq:
                seg += 1
            p = v[line, seg]
            dc = cq - c[p]
            iq = at(axis, line, q, ny, nx)
            fout[iq[0], iq[1], iq[2]] = wp.float32(dc * dc + get(fin, at(axis, line, p, ny, nx)))


@wp.kernel
def _root(f: wp.array3d(dtype=wp.float32)):
    k, j, i = wp.tid()
    f[k, j, i] = wp.sqrt(f[k, j, i])


@wp.func
def _relax(d: wp.array3d(dtype=wp.float32), lengths: wp.array4d(dtype=wp.float32), at: wp.vec3i, up: wp.vec3i,
           tolerance: float, changed: wp.array(dtype=wp.int32)):
    """Voxel ``at`` of the octant's coordinates from its three predecessors in that octant's order."""
    v = wp.vec3i(0, 0, 0)
    for axis in range(3):
        v[axis] = wp.where(up[axis] != 0, at[axis], d.shape[axis] - 1 - at[axis])
    here = d[v[0], v[1], v[2]]
    best = here
    for axis in range(3):
        if at[axis] > 0:
            u = wp.vec3i(v[0], v[1], v[2])
            u[axis] = wp.where(up[axis] != 0, v[axis] - 1, v[axis] + 1)
            e = wp.vec3i(v[0], v[1], v[2])
            e[axis] = wp.min(u[axis], v[axis])  # the edge between u and v is stored at the lower
            best = wp.min(best, d[u[0], u[1], u[2]] + lengths[axis, e[0], e[1], e[2]])
    if best < here:
        d[v[0], v[1], v[2]] = best
        if here - best > tolerance:
            changed[0] = 1


@wp.kernel
def _raster(d: wp.array3d(dtype=wp.float32), lengths: wp.array4d(dtype=wp.float32), up: wp.vec3i,
            tolerance: float, changed: wp.array(dtype=wp.int32)):
    """The whole octant sweep as one serial raster scan (one thread: the CPU)."""
    for a in range(d.shape[0]):
        for b in range(d.shape[1]):
            for c in range(d.shape[2]):
                _relax(d, lengths, wp.vec3i(a, b, c), up, tolerance, changed)


@wp.kernel
def _lines(d: wp.array3d(dtype=wp.float32), lengths: wp.array4d(dtype=wp.float32), axis: int, up: int,
           tolerance: float, changed: wp.array(dtype=wp.int32)):
    """One line sweep along ``axis`` (``up``: towards higher indices), one thread per grid line, each voxel
    relaxed from all six neighbours."""
    p, q = wp.tid()
    n = d.shape[axis]
    for t in range(n):
        s = wp.where(up != 0, t, n - 1 - t)
        v = wp.vec3i(s, p, q)
        if axis == 1:
            v = wp.vec3i(p, s, q)
        elif axis == 2:
            v = wp.vec3i(p, q, s)
        here = d[v[0], v[1], v[2]]
        best = here
        for a in range(3):
            if v[a] > 0:
                u = wp.vec3i(v[0], v[1], v[2])
                u[a] = v[a] - 1
                best = wp.min(best, d[u[0], u[1], u[2]] + lengths[a, u[0], u[1], u[2]])
            if v[a] < d.shape[a] - 1:
                u = wp.vec3i(v[0], v[1], v[2])
                u[a] = v[a] + 1
                best = wp.min(best, d[u[0], u[1], u[2]] + lengths[a, v[0], v[1], v[2]])
        if best < here:
            d[v[0], v[1], v[2]] = best
            if here - best > tolerance:
                changed[0] = 1


@wp.func
def _enqueue(voxel: wp.array(dtype=wp.int32), value: wp.array(dtype=wp.float32), link: wp.array(dtype=wp.int32),
             bucket: wp.array(dtype=wp.int32), state: wp.array(dtype=wp.int32), p: int, distance: float,
             width: float):
    """Queue voxel ``p`` at ``distance`` in its bucket (``nvos_kernels._sweeps.worklist_start``'s state)."""
    e = state[0]
    if e < 0:
        state[2] = 1  # the pool ran out
    else:
        state[0] = link[e]
        b = int(wp.int64(distance / width) & wp.int64(bucket.shape[0] - 1))
        voxel[e] = p
        value[e] = distance
        link[e] = bucket[b]
        bucket[b] = e
        state[1] = state[1] + 1


@wp.func
def _offer(d: wp.array3d(dtype=wp.float32), voxel: wp.array(dtype=wp.int32), value: wp.array(dtype=wp.float32),
           link: wp.array(dtype=wp.int32), bucket: wp.array(dtype=wp.int32), state: wp.array(dtype=wp.int32),
           k: int, j: int, i: int, distance: float, width: float):
    """Lower voxel (k, j, i) to ``distance`` if that is lower, and queue it."""
    if distance < d[k, j, i]:
        d[k, j, i] = distance
        _enqueue(voxel, value, link, bucket, state, (k * d.shape[1] + j) * d.shape[2] + i, distance, width)


@wp.kernel
def _worklist(d: wp.array3d(dtype=wp.float32), lengths: wp.array4d(dtype=wp.float32), start: wp.array(dtype=wp.int32),
              voxel: wp.array(dtype=wp.int32), value: wp.array(dtype=wp.float32), link: wp.array(dtype=wp.int32),
              bucket: wp.array(dtype=wp.int32), state: wp.array(dtype=wp.int32), count: int, width: float,
              first: wp.int64):
    """The work list as one serial loop (one thread: the CPU)."""
    nz, ny, nx = d.shape[0], d.shape[1], d.shape[2]
    for s in range(count):
        p = start[s]
        _enqueue(voxel, value, link, bucket, state, p, d[p // (ny * nx), p // nx % ny, p % nx], width)
    current = wp.int64(first)
    while state[1] > 0 and state[2] == 0:
        b = int(current & wp.int64(bucket.shape[0] - 1))
        e = bucket[b]
        if e < 0:
            current = current + wp.int64(1)
        else:
            bucket[b] = link[e]  # off the bucket, back to the pool
            link[e] = state[0]
            state[0] = e
            state[1] = state[1] - 1
            p = voxel[e]
            k, j, i = p // (ny * nx), p // nx % ny, p % nx
            v = d[k, j, i]
            if v >= value[e]:  # else stale: the voxel fell since, and a later entry has it
                if k > 0:
                    _offer(d, voxel, value, link, bucket, state, k - 1, j, i, v + lengths[0, k - 1, j, i], width)
                if k < nz - 1:
                    _offer(d, voxel, value, link, bucket, state, k + 1, j, i, v + lengths[0, k, j, i], width)
                if j > 0:
                    _offer(d, voxel, value, link, bucket, state, k, j - 1, i, v + lengths[1, k, j - 1, i], width)
                if j < ny - 1:
                    _offer(d, voxel, value, link, bucket, state, k, j + 1, i, v + lengths[1, k, j, i], width)
                if i > 0:
                    _offer(d, voxel, value, link, bucket, state, k, j, i - 1, v + lengths[2, k, j, i - 1], width)
                if i < nx - 1:
                    _offer(d, voxel, value, link, bucket, state, k, j, i + 1, v + lengths[2, k, j, i], width)


@wp.func
def _lower(d: wp.array(dtype=wp.float32), to_list: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
           marks: wp.array(dtype=wp.int32), q: int, distance: float, slot: int, mark: int):
    """Lower voxel ``q`` (flat) to ``distance`` if that is lower, and list it for the next round once."""
    if distance < d[q]:
        if distance < wp.atomic_min(d, q, distance):
            if wp.atomic_max(marks, q, mark) < mark:
                to_list[wp.atomic_add(counts, slot + 1, 1)] = q


#: the frontier's threads a launch on CUDA and on the CPU, each walking the round's list with that stride (the
#: list's length is read on the device, so the host launches a round without waiting for the last; on the CPU
#: Warp runs a launch's threads one after another)
FRONTIER_THREADS, FRONTIER_CPU_THREADS = 1 << 16, 1


@wp.kernel
def _frontier(d: wp.array(dtype=wp.float32), lengths: wp.array2d(dtype=wp.float32), nz: int, ny: int, nx: int,
              listed: wp.array(dtype=wp.int32), to_list: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
              marks: wp.array(dtype=wp.int32), far: wp.array(dtype=wp.int32), far_count: wp.array(dtype=wp.int32),
              far_marks: wp.array(dtype=wp.int32), slot: int, mark: int, epoch: int, bound: float, threads: int):
    """One round of the frontier (``nvos_kernels._sweeps.Frontier``), ``threads`` threads striding the list."""
    plane = ny * nx
    s = wp.tid()
    n = counts[slot]
    while s < n:
        p = listed[s]
        v = d[p]
        if v > bound:
            if wp.atomic_max(far_marks, p, epoch) < epoch:
                far[wp.atomic_add(far_count, 0, 1)] = p
        else:
            k, j, i = p // plane, p // nx % ny, p % nx
            if k > 0:
                _lower(d, to_list, counts, marks, p - plane, v + lengths[0, p - plane], slot, mark)
            if k < nz - 1:
                _lower(d, to_list, counts, marks, p + plane, v + lengths[0, p], slot, mark)
            if j > 0:
                _lower(d, to_list, counts, marks, p - nx, v + lengths[1, p - nx], slot, mark)
            if j < ny - 1:
                _lower(d, to_list, counts, marks, p + nx, v + lengths[1, p], slot, mark)
            if i > 0:
                _lower(d, to_list, counts, marks, p - 1, v + lengths[2, p - 1], slot, mark)
            if i < nx - 1:
                _lower(d, to_list, counts, marks, p + 1, v + lengths[2, p], slot, mark)
        s += threads


def geodesic_to_seeds(start, lengths, max_passes, tolerance, sweep=None):
    """From the ``start`` field (0 at seeds; not modified). ``sweep``: ``"raster"`` (octant scans), ``"lines"``,
    ``"worklist"`` or ``"frontier"`` (``nvos_kernels._sweeps``; None: the frontier on CUDA, the work list on the
    CPU). The frontier's rounds stride their lists with a fixed number of threads (:data:`FRONTIER_THREADS`)."""
    common.init(start.device)
    dev = start.device
    d = start.to(torch.float32, copy=True).contiguous()
    changed = torch.zeros(1, dtype=torch.int32, device=dev)
    order = sweep_order(dev, sweep, start.numel())
    if order == "frontier":
        state, flat_lengths = Frontier(d, lengths), lengths.reshape(3, -1)

        threads = FRONTIER_THREADS if dev.type == "cuda" else FRONTIER_CPU_THREADS

        def round_(slot: int, mark: int, epoch: int, bound: float) -> None:
            common.launch(_frontier, (threads,), [state.field, flat_lengths, *d.shape, *state.arrays(slot), slot, mark,
                                                  epoch, bound, threads], dev)

        state.run(Frontier.by_round(round_))
        return d
    if order == "worklist":
        arrays, count, width, first = worklist_start(d, lengths)
        common.launch(_worklist, (1,), [d, lengths, *arrays, count, width, first], dev)
        if int(arrays[-1][2]) == 0:
            return d
        order = "raster"  # the pool ran out: the passes finish from the list's upper bound
    for _ in passes(max_passes, changed):
        if order == "raster":
            for up in OCTANTS:
                common.launch(_raster, (1,), [d, lengths, wp.vec3i(*up), tolerance, changed], dev)
        else:
            for axis, up in LINE_SWEEPS:
                others = [n for a, n in enumerate(start.shape) if a != axis]
                common.launch(_lines, tuple(others), [d, lengths, axis, up, tolerance, changed], dev)
    return d


def distance_to_seeds(seeds, coords_z, coords_y, coords_x):
    common.init(seeds.device)
    shape = tuple(seeds.shape)
    dev = seeds.device
    a = torch.empty(shape, dtype=torch.float32, device=dev)
    b = torch.empty_like(a)
    common.launch(_seed_init, shape, [seeds, a], dev)
    for axis, c in ((2, coords_x), (1, coords_y), (0, coords_z)):
        n = shape[axis]
        lines = a.numel() // n
        v = torch.empty((lines, n), dtype=torch.int32, device=dev)
        zb = torch.empty((lines, n + 1), dtype=torch.float64, device=dev)
        common.launch(_envelope, (lines,), [a, b, c.contiguous(), v, zb, axis], dev)
        del v, zb
        a, b = b, a
    common.launch(_root, shape, [a], dev)
    return a
