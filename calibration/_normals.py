"""Surface normals of a scan: from its range image (fast, discontinuity-aware) or by KNN.

Organised scans (ring/column from the sensor) use their own grid, destaggered so that one
column is one azimuth in every row (Ouster data such as RELLIS-3D's is stored staggered: each
ring fires some columns off its neighbours). Unorganised scans are projected spherically first.
Where a projection is poor (many points hidden behind others in one pixel, as for a cloud
projected with the wrong beam table), open3d's KNN normals are the fallback.

Normals are unit vectors in the sensor frame, oriented towards the sensor (n . p <= 0).

Speed: the image code works on (3, H, W) planes, multiplies masks in instead of calling
``np.where``, and writes into scratch arrays kept in a per-thread ``Workspace``: on small VMs
the page faults of fresh full-scan temporaries otherwise cost more than the arithmetic.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np
import numpy.typing as npt

from annotator.core.errors import AnnotatorError
from annotator.core import Scan
from annotator.core.projection import RangeProjection, project
from annotator.core.sensors import SensorProfile

NormalMethod = Literal["auto", "range_image", "knn"]

# Share of valid points that must own their pixel for a spherical projection to be used.
MIN_OWNED_SHARE = 0.85
# Range-step gates of the neighbour differences (metres, share of range), see ``_gates``.
GATE_ABS, GATE_REL, MAX_REL = 0.05, 0.02, 0.25


class Workspace:
    """Scratch arrays reused across calls, by name and shape (a name may be used at several shapes).

    Values never survive a call: whatever a function returns to its caller is a fresh array.
    Within one call a name is looked up again to reach what an earlier step left there (the
    coordinates "pts", a quadrant's offsets), so arrays are only dropped by ``trim`` between
    calls, never inside ``__call__``.
    """

    MAX_ARRAYS = 512  # many scan sizes over time: start afresh beyond this

    def __init__(self) -> None:
        self._arrays: dict[tuple, np.ndarray] = {}

    def __call__(self, name: str, shape: tuple[int, ...], dtype: npt.DTypeLike = np.float32) -> np.ndarray:
        key = (name, shape, dtype)
        a = self._arrays.get(key)
        if a is None:
            a = self._arrays[key] = np.empty(shape, dtype)
        return a

    def trim(self) -> None:
        """Drop every array when there are too many; only at the start of a top-level call."""
        if len(self._arrays) >= self.MAX_ARRAYS:
            self._arrays.clear()


_local = threading.local()

# Threads for one scan's work (the image's two normal passes, parts of the point list); numpy releases
# the GIL inside its loops. ``ANNOTATOR_CALIB_THREADS=1`` turns it off.
THREADS = max(1, min(int(os.environ.get("ANNOTATOR_CALIB_THREADS", "0") or 0) or (os.cpu_count() or 1), 4))
_POOL: Optional[ThreadPoolExecutor] = None
_POOL_LOCK = threading.Lock()


def _forget_pool() -> None:
    """In a forked child the pool's threads do not exist: start a new pool there when needed."""
    global _POOL, _POOL_LOCK
    _POOL, _POOL_LOCK = None, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def parallel(tasks: list) -> list:
    """Run the callables, the first in this thread and the rest in the pool; their results in order.

    Pool threads never call ``parallel`` themselves (no nested waits): a call from a pool
    thread, with one task, or with ``THREADS`` 1 runs everything here, in order.
    """
    global _POOL
    if len(tasks) == 1 or THREADS < 2 or getattr(_local, "in_pool", False):
        return [t() for t in tasks]
    if _POOL is None:
        with _POOL_LOCK:
            if _POOL is None:
                _POOL = ThreadPoolExecutor(max_workers=THREADS - 1, thread_name_prefix="calibration",
                                           initializer=lambda: setattr(_local, "in_pool", True))
    futures = [_POOL.submit(_pool_task, t) for t in tasks[1:]]
    try:
        first = tasks[0]()
    finally:
        rest = [f.result() for f in futures]
    return [first] + rest


def _pool_task(task):
    """One task in a pool thread: its workspace is used by one task at a time, so trimming here is safe."""
    workspace().trim()
    return task()


def chunks(n: int, parts: int = 0, align: int = 1) -> list[tuple[int, int]]:
    """``parts`` (default ``THREADS``) contiguous (start, stop) ranges covering range(n)."""
    parts = max(1, min(parts or THREADS, n // max(align, 1) or 1))
    cuts = [(n * k // parts) // align * align for k in range(parts)] + [n]
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


def workspace() -> Workspace:
    """This thread's workspace."""
    ws = getattr(_local, "ws", None)
    if ws is None:
        ws = _local.ws = Workspace()
    return ws


@dataclass(frozen=True)
class NormalEstimate:
    """Per-point normals of one scan, in its original point order.

    Attributes:
        normals: (N, 3) float32 unit vectors, sensor frame, facing the sensor. Points without
            a usable neighbourhood get the ray back to the sensor, ``-p / |p|`` (so their
            cos_incidence is 1); invalid points get 0.
        ok: (N,) bool, True where the normal came from neighbouring points.
        method: ``"range_image"`` or ``"knn"``.
    """

    normals: npt.NDArray[np.float32]
    ok: npt.NDArray[np.bool_]
    method: str


def _roll_into(out: np.ndarray, a: np.ndarray, k: int, axis: int, wrap: bool) -> np.ndarray:
    """``out[.., i, ..] = a[.., i + k, ..]`` along ``axis`` (|k| < size); beyond the border: wrapped, or 0."""
    n = a.shape[axis]

    def sl(start, stop):
        idx = [slice(None)] * a.ndim
        idx[axis] = slice(start, stop)
        return tuple(idx)

    if k < 0:
        k = n + k if wrap else k
    if k >= 0:
        out[sl(0, n - k)] = a[sl(k, n)]
        out[sl(n - k, n)] = a[sl(0, k)] if wrap else 0
    else:  # only without wrap
        out[sl(-k, n)] = a[sl(0, n + k)]
        out[sl(0, -k)] = 0
    return out


def _gates(ws: Workspace, rng: np.ndarray, axis: int, step: int, wrap: bool,
           gate_abs: float, gate_rel: float, max_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """Which neighbours along one image axis continue a pixel's surface: (use_f, use_b), (H, W) bool.

    Both where their range steps agree within ``gate_abs + gate_rel * R`` (no depth edge between
    them: a central difference); at a depth edge only the neighbour closer in range; neither
    where that range step exceeds ``gate_abs + max_rel * R`` (an isolated return). An empty
    neighbour (R = 0) has a range step of R, so it never passes.
    """
    hw = rng.shape
    f32, b8 = np.float32, np.bool_
    d_f = _roll_into(ws("d_f", hw), rng, step, axis, wrap)
    d_b = _roll_into(ws("d_b", hw), rng, -step, axis, wrap)
    d_f -= rng  # range step forwards and backwards: same sign and size on a smooth surface
    np.subtract(rng, d_b, out=d_b)
    a_f = np.abs(d_f, out=ws("a_f", hw))
    a_b = np.abs(d_b, out=ws("a_b", hw))
    curv = np.subtract(d_f, d_b, out=d_f)
    np.abs(curv, out=curv)
    thr = np.minimum(a_f, a_b, out=d_b)
    thr *= f32(0.5)
    limit = np.multiply(rng, f32(gate_rel), out=ws("limit", hw))
    limit += f32(gate_abs)
    thr += limit
    central = np.less_equal(curv, thr, out=ws("central", hw, b8))
    np.multiply(rng, f32(max_rel), out=limit)
    limit += f32(gate_abs)
    closer_f = np.less_equal(a_f, a_b, out=ws("closer", hw, b8))
    either = np.logical_or(central, closer_f, out=ws("either", hw, b8))
    use_f = np.less_equal(a_f, limit, out=ws(f"use_f{axis}", hw, b8))
    use_f &= either
    np.logical_not(closer_f, out=closer_f)
    np.logical_or(central, closer_f, out=either)
    use_b = np.less_equal(a_b, limit, out=ws(f"use_b{axis}", hw, b8))
    use_b &= either
    return use_f, use_b


def _differences(ws: Workspace, key: str, xyz: np.ndarray, use_f: np.ndarray, use_b: np.ndarray, axis: int,
                 step: int, wrap: bool) -> tuple[np.ndarray, np.ndarray]:
    """Forward and backward differences (3, H, W) along ``axis``, 0 where the gate refused them."""
    hw = xyz.shape[1:]
    fwd = _roll_into(ws(key + "fwd", (3,) + hw), xyz, step, axis + 1, wrap)
    bwd = _roll_into(ws(key + "bwd", (3,) + hw), xyz, -step, axis + 1, wrap)
    fwd -= xyz
    np.subtract(xyz, bwd, out=bwd)
    fwd *= use_f
    bwd *= use_b
    return fwd, bwd


def _cross(ws: Workspace, key: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for (3, H, W) planes, into the workspace."""
    out = ws(key, a.shape)
    tmp = ws("cross_tmp", a.shape[1:])
    (ax, ay, az), (bx, by, bz) = a, b
    for o, (p, q, u, v) in zip(out, ((ay, bz, az, by), (az, bx, ax, bz), (ax, by, ay, bx))):
        np.multiply(p, q, out=o)
        o -= np.multiply(u, v, out=tmp)
    return out


def _dot(ws: Workspace, key: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Plane-wise a . b, (H, W), into the workspace."""
    out = np.multiply(a[0], b[0], out=ws(key, a.shape[1:]))
    tmp = ws("dot_tmp", a.shape[1:])
    out += np.multiply(a[1], b[1], out=tmp)
    out += np.multiply(a[2], b[2], out=tmp)
    return out


def _box_sum(ws: Workspace, planes: np.ndarray, window: tuple[int, int], wrap: bool) -> None:
    """Sum each (H, W) plane over a (rows, cols) window, in place (columns wrap if ``wrap``, rows end).

    Separable, by shifted in-place slice additions (no temporaries beyond one buffer).
    """
    kh, kw = window
    h, w = planes.shape[1:]
    src = ws("box_src", planes.shape)
    for radius, axis in ((kw // 2, 2), (kh // 2, 1)):
        if radius == 0:
            continue
        src[...] = planes
        n = planes.shape[axis]
        for k in range(1, radius + 1):
            def sl(a, b):
                idx = [slice(None)] * 3
                idx[axis] = slice(a, b)
                return tuple(idx)

            planes[sl(k, n)] += src[sl(0, n - k)]  # neighbour at -k
            planes[sl(0, n - k)] += src[sl(k, n)]  # neighbour at +k
            if wrap and axis == 2:
                planes[sl(0, k)] += src[sl(n - k, n)]
                planes[sl(n - k, n)] += src[sl(0, k)]


def _shift2_into(out: np.ndarray, a: np.ndarray, dr: int, dc: int) -> np.ndarray:
    """``out[.., i, j] = a[.., i + dr, (j + dc) mod W]``: rows end at the border (0 beyond), columns wrap."""
    h, w = a.shape[-2:]
    if dr >= 0:
        dst, src, zero = slice(0, h - dr), slice(dr, h), slice(h - dr, h)
    else:
        dst, src, zero = slice(-dr, h), slice(0, h + dr), slice(0, -dr)
    out[..., zero, :] = 0
    k = dc % w
    out[..., dst, : w - k] = a[..., src, k:]
    if k:
        out[..., dst, w - k:] = a[..., src, :k]
    return out


def _row_offsets(ws: Workspace, xyz: np.ndarray) -> dict:
    """{1: p_below - p, -1: p - p_above} (3, H, W), beyond the border the missing row is 0, and their
    squared lengths {"sq1": .., "sq-1": ..} (H, W); workspace memory."""
    hw = xyz.shape[1:]
    r1 = _shift2_into(ws("q_r1", xyz.shape), xyz, 1, 0)
    r1 -= xyz
    # p - p_above is the row above's p_below - p, shifted (the same values as subtracting).
    r_m = _shift2_into(ws("q_r-1", xyz.shape), r1, -1, 0)
    r_m[:, 0] = xyz[:, 0]  # no row above row 0: p - 0
    sq1 = _dot(ws, "q_sqr1", r1, r1)
    sq_m = _shift2_into(ws("q_sqr-1", hw), sq1, -1, 0)
    sq_m[0] = _dot(ws, "q_sq0", r_m[:, :1], r_m[:, :1])[0]
    return {1: r1, -1: r_m, "sq1": sq1, "sq-1": sq_m}


def _residual(ws: Workspace, e2: np.ndarray, den: np.ndarray, n: np.ndarray, d: np.ndarray, sq_c: np.ndarray,
              sq_r: np.ndarray, ok_d: np.ndarray, ok_a: np.ndarray, ok_b: np.ndarray) -> np.ndarray:
    """A quadrant's squared coplanarity residual into ``e2``, + 1e30 where a neighbour is empty (``ok_d`` is spoilt)."""
    f32 = np.float32
    t = _dot(ws, "q_t", n, d)
    np.multiply(t, t, out=e2)
    np.add(sq_c, sq_r, out=den)
    den *= _dot(ws, "q_nn", n, n)
    den += f32(1e-30)
    e2 /= den
    ok_d &= ok_a
    ok_d &= ok_b
    np.logical_not(ok_d, out=ok_d)
    e2 += np.multiply(ok_d, f32(1e30), out=den)
    return e2


def _keep_best(best_n: np.ndarray, best_e: np.ndarray, better: np.ndarray, n: np.ndarray, e2: np.ndarray,
               sign: int) -> None:
    """Where ``e2`` beats ``best_e``, take it and the normal ``sign * n`` (``n`` is spoilt)."""
    np.less(e2, best_e, out=better)
    np.minimum(e2, best_e, out=best_e)
    # A blend (masked copies, np.copyto where=, are several times slower): best + (s n - best) m,
    # for s = -1 as best - (n + best) m (the same bits).
    if sign > 0:
        n -= best_n
        n *= better
        best_n += n
    else:
        n += best_n
        n *= better
        best_n -= n


def _last_quadrant(ws: Workspace, xyz: np.ndarray, filled: np.ndarray, row_off: dict) -> tuple[np.ndarray, np.ndarray]:
    """Quadrant (-1, -1) on its own: -n and its residual, as ``_planar_quadrants`` has them (workspace memory).

    Its scratch reuses the smoothed pass's and the gates' arrays (call it after them): a smaller
    working set is a faster one.
    """
    hw = filled.shape
    b8 = np.bool_
    a = _shift2_into(ws("hfwd", (3,) + hw), xyz, 0, -1)
    a -= xyz  # p_left - p
    b = row_off[-1]  # p - p_above
    d = _shift2_into(ws("hbwd", (3,) + hw), xyz, -1, -1)
    d -= xyz
    n = _cross(ws, "vbwd", a, b)  # -(p_left - p) x (p_above - p); t and e2 alike up to sign
    e2 = _residual(ws, ws("d_f", hw), ws("d_b", hw), n, d, _dot(ws, "a_f", a, a), row_off["sq-1"],
                   _shift2_into(ws("l_okd", hw, b8), filled, -1, -1), _shift2_into(ws("l_oka", hw, b8), filled, 0, -1),
                   _shift2_into(ws("l_okb", hw, b8), filled, -1, 0))
    return n, e2


def _planar_quadrants(ws: Workspace, xyz: np.ndarray, filled: np.ndarray, best_n: Optional[np.ndarray] = None,
                      best_e: Optional[np.ndarray] = None, row_off=None,
                      quadrants: tuple = ((1, 1), (1, -1), (-1, 1), (-1, -1))) -> tuple[np.ndarray, np.ndarray, dict]:
    """Normal of the flattest of the four pixel quadrants, and its squared coplanarity residual.

    Quadrant (sr, sc) spans the pixel p, its column neighbour p_c, row neighbour p_r and the
    diagonal p_d. Its normal is n = (p_c - p) x (p_r - p); the residual is
    (n . (p_d - p))^2 / (|n|^2 (|p_c - p|^2 + |p_r - p|^2)), about the squared sine of the
    angle between the plane and the diagonal. A residual near 0 means the four returns lie on
    one plane (a planar facet): that quadrant's normal is then exact, sharper than any
    smoothed estimate. Quadrants with an empty neighbour get 1e30.

    ``quadrants``: (sr, sc) in the order they compete (ties: the earlier), a prefix of the
    default; the others can be added with ``_last_quadrant`` and ``_keep_best``.

    Returns:
        normal (3, H, W) (not unit, not oriented), residual (H, W) float32 (workspace memory,
        or ``best_n`` and ``best_e`` where given), and the row offsets {1: p_below - p,
        -1: p - p_above} (3, H, W) (0 for a missing row) in workspace memory (``row_off``,
        from ``_row_offsets``, where given; a callable is asked for them when they are needed).
    """
    hw = filled.shape
    f32 = np.float32

    def offset(name: str, dr: int, dc: int) -> np.ndarray:
        """Offset vector (3, H, W) to a neighbour."""
        vec = _shift2_into(ws(name, (3,) + hw), xyz, dr, dc)
        vec -= xyz
        return vec

    def ok_at(name: str, dr: int, dc: int) -> np.ndarray:
        """Whether the neighbour pixel is filled, (H, W)."""
        return _shift2_into(ws(name + "_ok", hw, np.bool_), filled, dr, dc)

    # Offsets towards -1 are the +1 offsets of the neighbour there, negated (exactly): they are
    # kept unnegated, p - p_left and p - p_above, and the sign is carried along instead (s).
    c1 = offset("q_c1", 0, 1)
    c_m = _shift2_into(ws("q_c-1", (3,) + hw), c1, 0, -1)
    row_off = row_off() if callable(row_off) else (row_off or _row_offsets(ws, xyz))
    r1, r_m = row_off[1], row_off[-1]
    cols = {1: (c1, ok_at("q_c1", 0, 1)), -1: (c_m, ok_at("q_c-1", 0, -1))}
    rows = {1: (r1, ok_at("q_r1", 1, 0)), -1: (r_m, ok_at("q_r-1", -1, 0))}
    # |p_c - p|^2 towards -1 is the +1 one of the neighbour there.
    sq_c1 = _dot(ws, "q_sqc1", c1, c1)
    sq = {"c1": sq_c1, "r1": row_off["sq1"], "c-1": _shift2_into(ws("q_sqc-1", hw), sq_c1, 0, -1),
          "r-1": row_off["sq-1"]}
    best_n = ws("q_best_n", (3,) + hw) if best_n is None else best_n
    best_e = ws("q_best_e", hw) if best_e is None else best_e
    best_n[...] = 0
    best_e[...] = f32(1e30)
    e2 = ws("q_e2", hw)
    den = ws("q_den", hw)
    better = ws("q_better", hw, np.bool_)
    for sr, sc in quadrants:
        (a, ok_a), (b, ok_b) = cols[sc], rows[sr]
        if sr == 1:  # diagonal offsets p_d - p; the row above's are the negated, shifted ones of the row below's
            d = offset(f"q_d{sc}", 1, sc)
        else:
            d = _shift2_into(ws("q_dm", (3,) + hw), ws(f"q_d{-sc}", (3,) + hw), -1, sc)
        n = _cross(ws, "q_n", a, b)  # s * (p_c - p) x (p_r - p), s = sr * sc; t and e2 alike up to sign
        _residual(ws, e2, den, n, d, sq[f"c{sc}"], sq[f"r{sr}"], ok_at("q_d", sr, sc), ok_a, ok_b)
        _keep_best(best_n, best_e, better, n, e2, sr * sc)
    return best_n, best_e, row_off


def _unit_facing(ws: Workspace, vec: np.ndarray, xyz: np.ndarray, ok_out: Optional[np.ndarray] = None,
                 mask: Optional[np.ndarray] = None) -> None:
    """Scale ``vec`` (3, H, W) in place to unit length, facing the sensor (flipped where n . p > 0).

    Zeroed outside ``mask``, or, with ``ok_out``, where |n| is about 0 (``ok_out`` gets where not).
    """
    f32 = np.float32
    hw = vec.shape[1:]
    norm2 = _dot(ws, "norm2", vec, vec)
    if ok_out is not None:
        mask = np.greater(norm2, f32(1e-24), out=ok_out)
    dot = _dot(ws, "facing", vec, xyz)
    sign = np.greater(dot, 0, out=ws("sign", hw, np.bool_))
    np.multiply(sign, f32(-2), out=dot)
    dot += f32(1)
    norm2 += f32(1e-30)
    np.sqrt(norm2, out=norm2)
    np.divide(dot, norm2, out=dot)
    dot *= mask
    vec *= dot


def _image_normals(ws: Workspace, xyz: np.ndarray, *, col_step: int, wrap: bool, smooth: tuple[int, int],
                   gate_abs: float, gate_rel: float, max_rel: float, flat_tol: float,
                   threads: bool = False, out: Optional[tuple[np.ndarray, np.ndarray]] = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``range_image_normals`` into workspace arrays (valid until the next call), or into ``out``.

    ``threads``: the planar-quadrant pass runs in the pool (its own workspace for scratch) while
    this thread computes the smoothed estimate; the same values as one thread.
    """
    hw = xyz.shape[1:]
    f32 = np.float32
    rng = np.sqrt(_dot(ws, "rng", xyz, xyz), out=ws("rng", hw))
    filled = np.greater(rng, 0, out=ws("filled0", hw, np.bool_))
    q_n, q_e2 = ws("q_best_n", (3,) + hw), ws("q_best_e", hw)
    flat = ws("flat", hw, np.bool_)

    offsets: list = [None]  # the row offsets, shared by both passes
    offsets_ready = threading.Event()

    def row_offsets() -> dict:
        offsets_ready.wait()
        if offsets[0] is None:
            raise AnnotatorError("range-image normals: the row offsets were not computed")
        return offsets[0]

    def planar(pws: Optional[Workspace], quadrants: tuple) -> None:
        # 2. Where a quadrant of direct neighbours is planar, its normal replaces the estimate
        #    (exact on planar facets; noisy real returns rarely pass and keep the smoothed one).
        _planar_quadrants(pws or workspace(), xyz, filled, q_n, q_e2, row_offsets, quadrants)

    def smoothed() -> tuple[np.ndarray, np.ndarray]:
        # 1. The general estimate: gated central differences along the row (step col_step) and
        #    across rows, crossed; one-sided at depth edges.
        hf, hb = _gates(ws, rng, 1, col_step, wrap, gate_abs, gate_rel, max_rel)
        th, t_tmp = _differences(ws, "h", xyz, hf, hb, 1, col_step, wrap)
        th += t_tmp
        vf, vb = _gates(ws, rng, 0, 1, False, gate_abs, gate_rel, max_rel)
        row_off = row_offsets()
        # Row offsets: below - p forwards, p - above backwards (``_differences``' values).
        tv = np.multiply(row_off[1], vf, out=ws("vfwd", xyz.shape))
        tv += np.multiply(row_off[-1], vb, out=ws("vbwd", xyz.shape))
        n = _cross(ws, "n", th, tv)
        # Unit length and facing the sensor (flip where n . p > 0); 0 where no normal exists.
        ok = ws("ok", hw, np.bool_)
        _unit_facing(ws, n, xyz, ok_out=ok)
        ok &= filled
        if smooth != (1, 1):
            # Sum neighbouring unit normals: averages range noise and fills pixels without one.
            _box_sum(ws, n, smooth, wrap)
            norm2 = _dot(ws, "norm2", n, n)
            np.greater(norm2, f32(1e-12), out=ok)
            ok &= filled
            norm2 += f32(1e-30)
            np.sqrt(norm2, out=norm2)
            np.divide(ok, norm2, out=norm2)
            n *= norm2
        return n, ok

    if threads and THREADS > 1:
        # Balanced: the pool has three quadrants, this thread the row offsets, the smoothed pass
        # and the fourth quadrant.
        def here() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            try:
                offsets[0] = _row_offsets(ws, xyz)
            finally:
                offsets_ready.set()
            return smoothed() + _last_quadrant(ws, xyz, filled, offsets[0])

        n, ok, n4, e4 = parallel([here, lambda: planar(None, ((1, 1), (1, -1), (-1, 1)))])[0]
    else:
        offsets[0] = _row_offsets(ws, xyz)
        offsets_ready.set()
        planar(ws, ((1, 1), (1, -1), (-1, 1), (-1, -1)))
        n, ok = smoothed()
        n4 = e4 = None
    n_out, ok_out = out if out is not None else (n, ok)

    def finish(r0: int, r1: int, fws: Optional[Workspace]) -> None:
        """Pixelwise, rows r0..r1: the best planar normal, unit and facing, where flat; else the smoothed one."""
        fws = fws or workspace()
        rows = slice(r0, r1)
        qn, qe, fl = q_n[:, rows], q_e2[rows], flat[rows]
        if n4 is not None:
            _keep_best(qn, qe, fws("q_better", qe.shape, np.bool_), n4[:, rows], e4[rows], -1)
        np.less(qe, f32(flat_tol * flat_tol), out=fl)
        fl &= filled[rows]
        _unit_facing(fws, qn, xyz[:, rows], mask=fl)
        keep = np.logical_not(fl, out=fws("keep", fl.shape, np.bool_))
        no = np.multiply(n[:, rows], keep, out=n_out[:, rows])
        no += qn
        np.logical_or(ok[rows], fl, out=ok_out[rows])

    parts = chunks(hw[0]) if threads else [(0, hw[0])]
    parallel([lambda r0=r0, r1=r1, k=k: finish(r0, r1, ws if k == 0 else None) for k, (r0, r1) in enumerate(parts)])
    return n_out, ok_out


def range_image_normals(
    xyz: npt.NDArray[np.float32], *, col_step: int = 1, wrap: bool = True, smooth: tuple[int, int] = (3, 3),
    gate_abs: float = 0.05, gate_rel: float = 0.02, max_rel: float = 0.25, flat_tol: float = 0.01,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    """Unit normals of a range image from neighbour differences (cross of two tangents).

    Args:
        xyz: (3, H, W) float32 planes x, y, z of each pixel, sensor frame, metres; 0 where empty.
        col_step: column distance of the horizontal neighbours; about row spacing / column
            spacing makes both baselines alike.
        wrap: the columns cover 360 degrees (column 0 neighbours column W-1).
        smooth: (rows, cols) window over which neighbouring unit normals are summed against
            range noise; (1, 1) turns it off. It also fills pixels whose own tangents failed.
        gate_abs, gate_rel: metres and share of range: range steps that still count as one surface.
        max_rel: largest range step, as a share of range, that a one-sided difference may span.
        flat_tol: where the four returns of one pixel quadrant (pixel, column neighbour, row
            neighbour, diagonal) are coplanar to within this sine of an angle, that quadrant's
            normal is used as is (exact on planar facets) instead of the smoothed estimate.

    Returns:
        normals: (3, H, W) float32 planes, unit, facing the sensor, 0 where ``ok`` is False.
        ok: (H, W) bool.
    """
    assert xyz.ndim == 3 and xyz.shape[0] == 3, "xyz must be (3, H, W) planes"
    xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    n, ok = _image_normals(Workspace(), xyz, col_step=col_step, wrap=wrap, smooth=smooth,
                           gate_abs=gate_abs, gate_rel=gate_rel, max_rel=max_rel, flat_tol=flat_tol)
    return n, ok


def knn_normals(points: npt.NDArray[np.float32], *, radius: float = 0.5, max_nn: int = 30) -> npt.NDArray[np.float32]:
    """open3d hybrid KNN normals (within ``radius`` m, at most ``max_nn`` neighbours), facing the sensor.

    Args:
        points: (M, 3) float32, sensor frame, metres (valid points only).

    Returns:
        (M, 3) float32 unit normals with n . p <= 0.
    """
    try:
        import open3d as o3d
    except ImportError as exc:  # pragma: no cover - open3d is a dependency
        raise AnnotatorError(f"KNN normals need open3d ({exc}); install it with: pip install open3d") from None
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    n = np.asarray(pc.normals, dtype=np.float32)
    n *= (np.float32(1) - np.float32(2) * (np.einsum("nc,nc->n", n, points) > 0))[:, None]
    return n


def normal_planes(scan: Scan, profile: Optional[SensorProfile] = None, *, projection: Optional[RangeProjection] = None,
                  method: NormalMethod = "auto", smooth: tuple[int, int] = (3, 3), flat_tol: float = 0.01,
                  knn_radius: float = 0.5, knn_max_nn: int = 30, ws: Optional[Workspace] = None
                  ) -> tuple[np.ndarray, np.ndarray, str]:
    """Per-point normals as (3, N) planes, ok (N,) and the method used; see ``estimate_normals``.

    The planes live in the workspace (valid until this thread's next call): callers that work
    on planes skip one (N, 3) copy.
    """
    if method not in ("auto", "range_image", "knn"):
        raise AnnotatorError(f"unknown normal method {method!r}: use auto, range_image or knn")
    profile = profile or scan.sensor
    ws = ws or workspace()
    ws.trim()  # before the first lookup: the caller reads "pts" and the planes after this returns
    n_pts = len(scan)
    valid = scan.valid
    points = scan.points
    pts = ws("pts", (3, n_pts + 1))  # a last zero column: what empty pixels show

    def fill() -> None:
        pts[:, :n_pts] = points.T
        pts[:, :n_pts] *= valid  # invalid points are empty pixels
        pts[:, n_pts] = 0

    # The grid (destagger shifts) and the coordinate planes side by side.
    if method == "knn":
        grid = None
    elif projection is None:
        grid = parallel([lambda: project(scan, profile), fill])[0]
    else:
        grid = projection
        fill()
    if grid is None or (method == "auto" and grid.owned_share < MIN_OWNED_SHARE):
        planes = np.zeros((3, n_pts), np.float32)
        idx = np.flatnonzero(valid)
        planes[:, idx] = knn_normals(scan.points[idx], radius=knn_radius, max_nn=knn_max_nn).T
        return planes, valid.copy(), "knn"
    h, w = grid.shape
    # Horizontal neighbours about as far apart in angle as vertical ones (OS1-64 x 2048: 3).
    vert = (profile.fov_up_deg - profile.fov_down_deg) / max(h - 1, 1)
    col_step = max(1, int(round(vert / (360.0 / w))))
    flat = ws("flat_n", (3, h * w + 1))
    flat_ok = ws("flat_ok", (h * w + 1,), np.bool_)
    planes = ws("normal_planes", (3, n_pts))
    ok = ws("normal_ok", (n_pts,), np.bool_)
    point_parts = chunks(n_pts, align=1024)

    xyz = ws("xyz", (3, h * w))

    owner = grid.owner.reshape(-1)

    def image_part(a: int, b: int) -> None:
        np.take(pts, owner[a:b], axis=1, mode="wrap", out=xyz[:, a:b])  # -1: the zero column

    parallel([lambda a=a, b=b: image_part(a, b) for a, b in chunks(h * w, align=w)])
    _image_normals(ws, xyz.reshape(3, h, w), col_step=col_step, wrap=True, smooth=smooth, gate_abs=GATE_ABS,
                   gate_rel=GATE_REL, max_rel=MAX_REL, flat_tol=flat_tol, threads=True,
                   out=(flat[:, : h * w].reshape(3, h, w), flat_ok[: h * w].reshape(h, w)))
    flat[:, h * w] = 0
    flat_ok[h * w] = False

    def gather(a: int, b: int) -> None:
        lin = grid.lin[a:b]  # -1 (unprojected points): the zero column
        for c in range(3):
            np.take(flat[c], lin, out=planes[c, a:b], mode="wrap")
            planes[c, a:b] *= valid[a:b]
        np.take(flat_ok, lin, out=ok[a:b], mode="wrap")
        ok[a:b] &= valid[a:b]

    parallel([lambda a=a, b=b: gather(a, b) for a, b in point_parts])
    ok = ok.copy()
    # Points without a neighbourhood: the surface is assumed to face the sensor (cos 1).
    miss = np.flatnonzero(valid & ~ok)
    if miss.size:
        p = scan.points[miss]
        planes[:, miss] = (-p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-9)).T
    return planes, ok, "range_image"


def estimate_normals(scan: Scan, profile: Optional[SensorProfile] = None, *,
                     projection: Optional[RangeProjection] = None, method: NormalMethod = "auto",
                     smooth: tuple[int, int] = (3, 3), flat_tol: float = 0.01, knn_radius: float = 0.5,
                     knn_max_nn: int = 30) -> NormalEstimate:
    """Normals of every point of ``scan``, in its original order.

    Args:
        scan: any scan; organised scans use their grid, others a spherical projection with the
            rows and columns of ``profile`` (default: the scan's sensor).
        projection: the scan's grid (``annotator.core.projection.project``); computed when None.
        method: ``"range_image"``, ``"knn"`` (open3d), or ``"auto"``: the range image unless
            the projection hides more than 15 % of the points behind others.
        smooth, flat_tol: range-image options, see ``range_image_normals``.
        knn_radius, knn_max_nn: open3d search parameters (metres, count).
    """
    planes, ok, used = normal_planes(scan, profile, projection=projection, method=method, smooth=smooth, flat_tol=flat_tol,
                                     knn_radius=knn_radius, knn_max_nn=knn_max_nn)
    return NormalEstimate(np.ascontiguousarray(planes.T), ok, used)
