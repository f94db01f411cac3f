"""Taichi distances to seeds (CPU and CUDA): exact separable EDT on rectilinear grids, and
shortest paths over the 6-connected grid (the orders of ``nvos_kernels._sweeps``).

Geodesic, for grids of 2³¹ voxels or more: raster sweeps in the eight octant orders (a pass), each voxel
relaxed from its three predecessors in that order; a path monotone in one octant is found in one pass,
passes repeat until one changes nothing. That is the CPU's order there: a sweep is one serial raster
scan. On CUDA a pass is six line sweeps instead (``sweep="lines"``): along each axis, each way, one
thread per grid line walks it relaxing every voxel from all six neighbours — one launch each (a
wavefront order would need one launch per diagonal plane, ~22,000 a pass at the paper's MPI size, each
costing more in launch than in work). Threads read neighbours that other threads are writing; a
distance only ever falls to another path's length, so a stale read costs at most an extra pass, and the
fixed point is the same. Below 2³¹ voxels (int32 flat indices) the CPU runs a serial work list
(``sweep="worklist"``, ``nvos_kernels._sweeps``; resumed from an earlier field, only the voxels the new
seeds lower are visited) and CUDA a frontier of parallel relaxations (``sweep="frontier"``).

One thread per grid line per axis runs the Felzenszwalb–Huttenlocher lower envelope of the
parabolas ``q -> (c - c_q)² + f(q)`` at the line's actual coordinates ``c_q`` (so any sorted,
irregular spacing works). Parabola intersections are computed in float64 in the well-conditioned
form ``s = (f_q - f_p) / (2 (c_q - c_p)) + (c_q + c_p) / 2``. Scratch per axis: the envelope's
vertex indices (int32) and breakpoints (float64) per line: 12 bytes per voxel, plus two float32
buffers of squared distance.
"""

# no ``from __future__ import annotations``: Taichi reads kernel annotations as objects

import functools
import math

import torch

from .. import _sweeps
from .._backend import taichi_init
from .._sweeps import LINE_SWEEPS, OCTANTS, Frontier, passes, sweep_order, worklist_start


@functools.cache
def _kernels():
    import taichi as ti

    f3 = ti.types.ndarray(dtype=ti.f32, ndim=3)
    u3 = ti.types.ndarray(dtype=ti.u8, ndim=3)
    c1 = ti.types.ndarray(dtype=ti.f64, ndim=1)
    i2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
    d2 = ti.types.ndarray(dtype=ti.f64, ndim=2)
    inf = ti.math.inf

    @ti.kernel
    def seed_init(seeds: u3, f: f3):
        for k, j, i in ti.ndrange(seeds.shape[0], seeds.shape[1], seeds.shape[2]):
            f[k, j, i] = 0.0 if seeds[k, j, i] != 0 else inf

    @ti.func
    def at(axis: ti.template(), line, p, ny, nx):
        k, j, i = 0, 0, 0
        if ti.static(axis == 0):
            k, j, i = p, line // nx, line % nx
        elif ti.static(axis == 1):
            k, j, i = line // nx, p, line % nx
        else:
            k, j, i = line // ny, line % ny, p
        return ti.Vector([k, j, i])

    @ti.kernel
    def envelope(fin: f3, fout: f3, c: c1, v: i2, zb: d2, axis: ti.template()):
        ny, nx = fin.shape[1], fin.shape[2]
        n = c.shape[0]
        for line in range(v.shape[0]):
            top = -1  # index of the last parabola of the envelope
            for q in range(n):
                iq = at(axis, line, q, ny, nx)
                fq = ti.cast(fin[iq[0], iq[1], iq[2]], ti.f64)
                if fq < inf:
                    cq = c[q]
                    if top < 0:
                        top = 0
                        v[line, 0] = q
                        zb[line, 0] = -inf
                        zb[line, 1] = inf
                    else:
                        s = ti.cast(0.0, ti.f64)
                        while True:
                            p = v[line, top]
                            ip = at(axis, line, p, ny, nx)
                            fp = ti.cast(fin[ip[0], ip[1], ip[2]], ti.f64)
                            cp = c[p]
                            s = (fq - fp) / (2.0 * (cq - cp)) + 0.5 * (cq + cp)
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
                    fout[iq[0], iq[1], iq[2]] = inf
            else:
                seg = 0
                for q in range(n):
                    cq = c[q]
                    while zb[line, seg + 1] < cq:
                        seg += 1
                    p = v[line, seg]
                    ip = at(axis, line, p, ny, nx)
                    dc = cq - c[p]
                    iq = at(axis, line, q, ny, nx)
                    fout[iq[0], iq[1], iq[2]] = ti.cast(
                        dc * dc + ti.cast(fin[ip[0], ip[1], ip[2]], ti.f64), ti.f32
                    )

    @ti.kernel
    def root(f: f3):
        for k, j, i in ti.ndrange(f.shape[0], f.shape[1], f.shape[2]):
            f[k, j, i] = ti.sqrt(f[k, j, i])

    return seed_init, envelope, root


#: frontier rounds a launch (even; a divisor of the chunk, ``nvos_kernels._sweeps.FRONTIER_CHUNK``): 8 trade ~2 s of
#: first compilation for an eighth of the launches' Python overhead
FRONTIER_UNROLL = 8


@functools.cache
def _sweep_kernels():
    import taichi as ti

    f3 = ti.types.ndarray(dtype=ti.f32, ndim=3)
    f4 = ti.types.ndarray(dtype=ti.f32, ndim=4)
    i1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    f1 = ti.types.ndarray(dtype=ti.f32, ndim=1)
    v3 = ti.types.vector(3, ti.i32)

    @ti.func
    def relax(d: ti.template(), lengths: ti.template(), k, j, i, dk, dj, di, tolerance, changed: ti.template()):
        """Voxel (k, j, i) from its predecessors (k − dk, j, i), (k, j − dj, i), (k, j, i − di) (a 0 step: none)."""
        here = d[k, j, i]
        best = here
        if dk != 0:
            best = ti.min(best, d[k - dk, j, i] + lengths[0, ti.min(k, k - dk), j, i])
        if dj != 0:
            best = ti.min(best, d[k, j - dj, i] + lengths[1, k, ti.min(j, j - dj), i])
        if di != 0:
            best = ti.min(best, d[k, j, i - di] + lengths[2, k, j, ti.min(i, i - di)])
        if best < here:
            d[k, j, i] = best
            if here - best > tolerance:
                changed[0] = 1

    @ti.func
    def position(a, n, up):
        """Index and step (towards the predecessor; 0 at the start) of octant coordinate ``a`` along one axis."""
        return (a if up != 0 else n - 1 - a), (0 if a == 0 else (1 if up != 0 else -1))

    @ti.kernel
    def raster(d: f3, lengths: f4, up: v3, tolerance: ti.f32, changed: i1):
        """The whole octant sweep as one serial raster scan (the CPU: no launch per wavefront); each level's
        index worked out once per loop level."""
        ti.loop_config(serialize=True)
        for a in range(d.shape[0]):
            k, dk = position(a, d.shape[0], up[0])
            for b in range(d.shape[1]):
                j, dj = position(b, d.shape[1], up[1])
                for c in range(d.shape[2]):
                    i, di = position(c, d.shape[2], up[2])
                    relax(d, lengths, k, j, i, dk, dj, di, tolerance, changed)

    @ti.func
    def relax_all(d: ti.template(), lengths: ti.template(), k, j, i, tolerance, changed: ti.template()):
        """Voxel (k, j, i) from all six neighbours."""
        here = d[k, j, i]
        best = here
        if k > 0:
            best = ti.min(best, d[k - 1, j, i] + lengths[0, k - 1, j, i])
        if k < d.shape[0] - 1:
            best = ti.min(best, d[k + 1, j, i] + lengths[0, k, j, i])
        if j > 0:
            best = ti.min(best, d[k, j - 1, i] + lengths[1, k, j - 1, i])
        if j < d.shape[1] - 1:
            best = ti.min(best, d[k, j + 1, i] + lengths[1, k, j, i])
        if i > 0:
            best = ti.min(best, d[k, j, i - 1] + lengths[2, k, j, i - 1])
        if i < d.shape[2] - 1:
            best = ti.min(best, d[k, j, i + 1] + lengths[2, k, j, i])
        if best < here:
            d[k, j, i] = best
            if here - best > tolerance:
                changed[0] = 1

    @ti.kernel
    def lines(d: f3, lengths: f4, axis: ti.template(), up: ti.i32, tolerance: ti.f32, changed: i1):
        """One line sweep along ``axis`` (``up``: towards higher indices), one thread per grid line."""
        if ti.static(axis == 0):
            for j, i in ti.ndrange(d.shape[1], d.shape[2]):
                for a in range(d.shape[0]):
                    relax_all(d, lengths, a if up != 0 else d.shape[0] - 1 - a, j, i, tolerance, changed)
        elif ti.static(axis == 1):
            for k, i in ti.ndrange(d.shape[0], d.shape[2]):
                for b in range(d.shape[1]):
                    relax_all(d, lengths, k, b if up != 0 else d.shape[1] - 1 - b, i, tolerance, changed)
        else:
            for k, j in ti.ndrange(d.shape[0], d.shape[1]):
                for c in range(d.shape[2]):
                    relax_all(d, lengths, k, j, c if up != 0 else d.shape[2] - 1 - c, tolerance, changed)

    @ti.func
    def enqueue(voxel: ti.template(), value: ti.template(), link: ti.template(), bucket: ti.template(),
                state: ti.template(), p, distance, width):
        """Queue voxel ``p`` at ``distance`` in its bucket (``nvos_kernels._sweeps.worklist_start``'s state)."""
        e = state[0]
        if e < 0:
            state[2] = 1  # the pool ran out
        else:
            state[0] = link[e]
            b = ti.cast(ti.cast(distance / width, ti.i64) & (bucket.shape[0] - 1), ti.i32)
            voxel[e], value[e], link[e] = p, distance, bucket[b]
            bucket[b] = e
            state[1] += 1

    @ti.func
    def offer(d: ti.template(), voxel: ti.template(), value: ti.template(), link: ti.template(),
              bucket: ti.template(), state: ti.template(), k, j, i, distance, width):
        """Lower voxel (k, j, i) to ``distance`` if that is lower, and queue it."""
        if distance < d[k, j, i]:
            d[k, j, i] = distance
            enqueue(voxel, value, link, bucket, state, (k * d.shape[1] + j) * d.shape[2] + i, distance, width)

    @ti.kernel
    def worklist(d: f3, lengths: f4, start: i1, voxel: i1, value: f1, link: i1, bucket: i1, state: i1,
                 count: ti.i32, width: ti.f32, first: ti.i64):
        """The work list (``nvos_kernels._sweeps``) as one serial loop."""
        nz, ny, nx = d.shape[0], d.shape[1], d.shape[2]
        ti.loop_config(serialize=True)
        for _ in range(1):
            for s in range(count):
                p = start[s]
                enqueue(voxel, value, link, bucket, state, p, d[p // (ny * nx), p // nx % ny, p % nx], width)
            current = first
            while state[1] > 0 and state[2] == 0:
                b = ti.cast(current & (bucket.shape[0] - 1), ti.i32)
                e = bucket[b]
                if e < 0:
                    current += 1
                else:
                    bucket[b], link[e], state[0] = link[e], state[0], e  # off the bucket, back to the pool
                    state[1] -= 1
                    p = voxel[e]
                    k, j, i = p // (ny * nx), p // nx % ny, p % nx
                    v = d[k, j, i]
                    if v >= value[e]:  # else stale: the voxel fell since, and a later entry has it
                        if k > 0:
                            offer(d, voxel, value, link, bucket, state, k - 1, j, i, v + lengths[0, k - 1, j, i], width)
                        if k < nz - 1:
                            offer(d, voxel, value, link, bucket, state, k + 1, j, i, v + lengths[0, k, j, i], width)
                        if j > 0:
                            offer(d, voxel, value, link, bucket, state, k, j - 1, i, v + lengths[1, k, j - 1, i], width)
                        if j < ny - 1:
                            offer(d, voxel, value, link, bucket, state, k, j + 1, i, v + lengths[1, k, j, i], width)
                        if i > 0:
                            offer(d, voxel, value, link, bucket, state, k, j, i - 1, v + lengths[2, k, j, i - 1], width)
                        if i < nx - 1:
                            offer(d, voxel, value, link, bucket, state, k, j, i + 1, v + lengths[2, k, j, i], width)

    f2 = ti.types.ndarray(dtype=ti.f32, ndim=2)

    @ti.func
    def lower(d: ti.template(), lists: ti.template(), row: ti.template(), counts: ti.template(), marks: ti.template(),
              q, distance, slot, mark):
        """Lower voxel ``q`` (flat) to ``distance`` if that is lower, and list it in ``row`` for the next round
        once."""
        if distance < d[q]:
            if distance < ti.atomic_min(d[q], distance):
                if ti.atomic_max(marks[q], mark) < mark:
                    lists[row, ti.atomic_add(counts[slot + 1], 1)] = q

    i2 = ti.types.ndarray(dtype=ti.i32, ndim=2)

    @ti.func
    def relax_listed(d: ti.template(), lengths: ti.template(), nz, ny, nx, lists: ti.template(), row: ti.template(),
                     counts: ti.template(), marks: ti.template(), far: ti.template(), far_count: ti.template(),
                     far_marks: ti.template(), s, slot, mark, epoch, bound):
        """Entry ``s`` of list ``row`` in a round: within ``bound`` it relaxes its six neighbours, those lowered
        listed in the other row; beyond it, it goes to the far list."""
        plane = ny * nx
        p = lists[row, s]
        v = d[p]
        if v > bound:
            if ti.atomic_max(far_marks[p], epoch) < epoch:
                far[ti.atomic_add(far_count[0], 1)] = p
        else:
            k, j, i = p // plane, p // nx % ny, p % nx
            to_list = ti.static(1 - row)
            if k > 0:
                lower(d, lists, to_list, counts, marks, p - plane, v + lengths[0, p - plane], slot, mark)
            if k < nz - 1:
                lower(d, lists, to_list, counts, marks, p + plane, v + lengths[0, p], slot, mark)
            if j > 0:
                lower(d, lists, to_list, counts, marks, p - nx, v + lengths[1, p - nx], slot, mark)
            if j < ny - 1:
                lower(d, lists, to_list, counts, marks, p + nx, v + lengths[1, p], slot, mark)
            if i > 0:
                lower(d, lists, to_list, counts, marks, p - 1, v + lengths[2, p - 1], slot, mark)
            if i < nx - 1:
                lower(d, lists, to_list, counts, marks, p + 1, v + lengths[2, p], slot, mark)

    @functools.cache
    def frontier(rounds: int):
        """A kernel of ``rounds`` (even) rounds of the frontier (``nvos_kernels._sweeps.Frontier``) over the flat
        field in one launch from Python, from round ``first`` of a chunk: each round is a parallel loop of its own
        (the device finishes one before the next starts, and reads each round's list length itself), the two
        lists swapping rows from round to round. A launch costs ~0.3 ms of Python for its dozen arguments on this
        CPU, which a frontier of a launch a round paid every round; the rounds' loops are unrolled, so compiling
        takes longer the more there are (on this CPU 0.9 s for 4, 6.6 s for 16: :data:`FRONTIER_UNROLL`)."""

        @ti.kernel
        def chunk(d: f1, lengths: f2, nz: ti.i32, ny: ti.i32, nx: ti.i32, lists: i2, counts: i1, marks: i1,
                  far: i1, far_count: i1, far_marks: i1, first: ti.i32, mark: ti.i32, epoch: ti.i32, bound: ti.f32):
            for r in ti.static(range(rounds)):
                for s in range(counts[first + r]):
                    relax_listed(d, lengths, nz, ny, nx, lists, ti.static(r % 2), counts, marks, far, far_count,
                                 far_marks, s, first + r, mark + r, epoch, bound)

        return chunk

    return raster, lines, worklist, frontier


def geodesic_to_seeds(start, lengths, max_passes, tolerance, sweep=None):
    """From the ``start`` field (0 at seeds; not modified). ``sweep``: ``"raster"`` (octant scans), ``"lines"``,
    ``"worklist"`` or ``"frontier"`` (``nvos_kernels._sweeps``; None: the frontier on CUDA, the work list on the
    CPU)."""
    taichi_init(start.device)
    raster, lines, worklist, frontier = _sweep_kernels()
    d = start.to(torch.float32, copy=True).contiguous()
    changed = torch.zeros(1, dtype=torch.int32, device=start.device)
    order = sweep_order(start.device, sweep, start.numel())
    if order == "frontier":
        state, flat_lengths = Frontier(d, lengths), lengths.reshape(3, -1)
        unroll = math.gcd(FRONTIER_UNROLL, _sweeps.FRONTIER_CHUNK)  # even, as the chunk is
        kernel = frontier(unroll)

        def chunk(mark: int, epoch: int, bound: float) -> None:
            for first in range(0, _sweeps.FRONTIER_CHUNK, unroll):
                kernel(state.field, flat_lengths, *d.shape, *state.chunk_arrays(), first, mark + first, epoch, bound)

        state.run(chunk)
        return d
    if order == "worklist":
        arrays, count, width, first = worklist_start(d, lengths)
        worklist(d, lengths, *arrays, count, width, first)
        if int(arrays[-1][2]) == 0:
            return d
        order = "raster"  # the pool ran out: the passes finish from the list's upper bound
    for _ in passes(max_passes, changed):
        if order == "raster":
            for up in OCTANTS:
                raster(d, lengths, up, tolerance, changed)
        else:
            for axis, up in LINE_SWEEPS:
                lines(d, lengths, axis, up, tolerance, changed)
    return d


def distance_to_seeds(seeds, coords_z, coords_y, coords_x):
    taichi_init(seeds.device)
    seed_init, envelope, root = _kernels()
    shape = tuple(seeds.shape)
    a = torch.empty(shape, dtype=torch.float32, device=seeds.device)
    b = torch.empty_like(a)
    seed_init(seeds.view(torch.uint8), a)
    for axis, c in ((2, coords_x), (1, coords_y), (0, coords_z)):
        n = shape[axis]
        lines = a.numel() // n
        v = torch.empty((lines, n), dtype=torch.int32, device=seeds.device)
        zb = torch.empty((lines, n + 1), dtype=torch.float64, device=seeds.device)
        envelope(a, b, c.contiguous(), v, zb, axis)
        del v, zb
        a, b = b, a
    root(a)
    return a
