"""One compiled pass for the tail of a local GNN layer at inference: add, LayerNorm, ReLU, pool.

The pooling GNN works on packed points (boxplan.model.network.PackedPoints): the valid points of every
element as rows of one [P, W] tensor, each element's rows contiguous and in point order. In eager
torch the tail of a layer (the element and point terms, LayerNorm, ReLU, the segment pool) is several
passes over that tensor, and at batch 1 those passes, not the matmuls, were much of the network's time.
This kernel does the same arithmetic row by row while each point's W values sit in L1 cache, elements
split over as many threads as torch is set to use (on one, a serial copy that never starts numba's
threading layer).

It runs only where no gradient is recorded (numba has no autograd); training uses the torch path,
and the tests hold the two to float32 rounding.

`pack_indices` is the packing's index work (which rows, which element, which point index) in one pass
over the masks, for training and inference alike: in torch it was a few dozen small operations a
forward.

At inference two more passes stand in for chains of small torch operations whose fixed costs, not
their arithmetic, dominated a batch-1 forward: `encode_packed`, the point encoders on the valid points
read straight from the Batch, and `ego_attention`, the descriptor and the ego query's attention on
weights composed once (PlannerNet.folded_attention).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numba
import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

READOUT_CODES = {"sum": 0, "max": 1, "mean": 2}


def fused_available(z: Tensor) -> bool:
    """True when the compiled tail can stand in for the torch one: float32 on the CPU, no gradient."""
    return not torch.is_grad_enabled() and z.dtype == torch.float32 and z.device.type == "cpu"


def norm_relu_pool(
    z: Tensor,
    starts: Tensor,
    position: Tensor,
    norm: torch.nn.LayerNorm,
    readout: str,
    element_term: Tensor | None = None,
    point_term: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """h = ReLU(LayerNorm(z + element_term[element] + point_term[position])) and its pool per element.

    z [P, W] float32 packed points (overwritten with h), starts [R + 1] int64 (element r's rows are
    starts[r]:starts[r + 1]), position [P] int64 each row's point index, element_term [R, W] or None,
    point_term [L, W] or None (L > max position) -> h [P, W], aggregate [R, W] (sum, max or mean over
    each element's rows; 0 for an element without any).
    """
    width = z.shape[-1]
    elements = starts.shape[0] - 1
    z = z.contiguous()
    rows = z.numpy()
    elem = _rows_or_zeros(element_term, (elements, width))
    point = _rows_or_zeros(point_term, (1, width))
    if point_term is None:
        position = torch.zeros_like(position)  # every row reads the one zero row
    agg = np.empty((elements, width), dtype=np.float32)
    gamma, beta = norm.weight.detach().numpy(), norm.bias.detach().numpy()
    norm_relu_pool_arrays(rows, starts.contiguous().numpy(), position.contiguous().numpy(), elem, point, gamma,
                          beta, np.float32(norm.eps), READOUT_CODES[readout], agg)
    return z, torch.from_numpy(agg)


def norm_relu_pool_arrays(
    rows: np.ndarray, starts: np.ndarray, position: np.ndarray, elem: np.ndarray, point: np.ndarray,
    gamma: np.ndarray, beta: np.ndarray, eps: np.float32, readout: int, agg: np.ndarray,
) -> None:
    """`norm_relu_pool` on arrays: rows [P, W] float32 overwritten with h, elem [R, W] and point [L, W]
    (zeros where there is no term), readout a READOUT_CODES value, agg [R, W] written. On one torch
    thread the serial pass, else elements split over that many of numba's threads."""
    args = (rows, starts, position, elem, point, gamma, beta, eps, readout, agg)
    threads = torch.get_num_threads()  # torch's knob, for this call only
    if threads == 1:
        _norm_relu_pool_serial(*args)
    else:
        with numba_threads(threads):
            _norm_relu_pool(*args)


@contextlib.contextmanager
def numba_threads(count: int) -> Iterator[None]:
    """numba's thread count set to `count` (at most its pool) inside the block, and put back after it, so
    the caller's own numba setting is left as it was."""
    before = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(count), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(before)


def _rows_or_zeros(term: Tensor | None, shape: tuple[int, int]) -> np.ndarray:
    """`term` as a C-contiguous float32 array, or zeros of `shape` where there is none."""
    if term is None:
        return np.zeros(shape, dtype=np.float32)
    return np.ascontiguousarray(term.numpy())


@njit(cache=True, fastmath=True, inline="always")
def _norm_relu_pool_element(z, a, b, position, e, point, gamma, beta, eps, readout, out):
    """One element in place: its valid points z[a:b] [n, W], position[a:b] their indices into point
    [L, W], e [W] added to every point; out [W] its pool. fastmath lets the row sums vectorise (in
    another order, within float32 rounding: the tests compare with the torch path). Rows are indexed
    in z itself, not through per-element views: that was a third of the pass's time."""
    width = z.shape[1]
    inv_width = np.float32(1.0 / width)
    zero = np.float32(0.0)
    out[:] = zero
    for i in range(a, b):
        p = point[position[i]]
        total = zero
        for w in range(width):
            v = z[i, w] + e[w] + p[w]
            z[i, w] = v
            total += v
        mean = total * inv_width
        spread = zero
        for w in range(width):
            d = z[i, w] - mean
            spread += d * d
        rstd = np.float32(1.0) / np.sqrt(spread * inv_width + eps)
        if readout == 1:  # the pool in the same pass as the row's last write
            for w in range(width):
                h = max((z[i, w] - mean) * rstd * gamma[w] + beta[w], zero)
                z[i, w] = h
                out[w] = max(out[w], h)
        else:
            for w in range(width):
                h = max((z[i, w] - mean) * rstd * gamma[w] + beta[w], zero)
                z[i, w] = h
                out[w] += h
    if readout == 2 and b > a:
        for w in range(width):
            out[w] /= b - a


@njit(cache=True, fastmath=True, parallel=True)
def _norm_relu_pool(z, starts, position, elem, point, gamma, beta, eps, readout, agg):
    """In place on z [P, W]; elem [R, W] and point [L, W] added (zeros where the caller has none);
    agg [R, W] out. Elements split over numba's threads."""
    for r in prange(agg.shape[0]):
        _norm_relu_pool_element(z, starts[r], starts[r + 1], position, elem[r], point, gamma, beta, eps, readout, agg[r])


@njit(cache=True, fastmath=True)
def _norm_relu_pool_serial(z, starts, position, elem, point, gamma, beta, eps, readout, agg):
    """`_norm_relu_pool` on the calling thread: it never starts numba's threading layer, whose OpenMP
    workers keep spinning after a parallel call and slow the torch work beside them."""
    for r in range(agg.shape[0]):
        _norm_relu_pool_element(z, starts[r], starts[r + 1], position, elem[r], point, gamma, beta, eps, readout, agg[r])


@njit(cache=True)
def _mark_valid(mask, valid):
    """mask [N, L] bool -> (elements with a valid point, valid points); valid [N] set where an element has one."""
    count = points = 0
    for n in range(mask.shape[0]):
        for i in range(mask.shape[1]):
            if mask[n, i]:
                valid[n] = True
                points += 1
        count += valid[n]
    return count, points


@njit(cache=True)
def pack_indices(ego_mask, agents_mask, map_mask, agents_type, map_type, agent_offset, map_offset):
    """Where every valid point goes when packed (boxplan.model.network.pack_elements), in one pass.

    ego_mask [B, H], agents_mask [B, N, Ha], map_mask [B, M, Pm] bool; agents_type [B, N], map_type
    [B, M] int64. Element order: per sample the ego, then its valid agents, then its valid map elements,
    each kind in its Batch order; E = 1 + Ka + Km with K a kind's largest valid count in the batch.
    Returns (sources, order, element [P], position [P], counts [B * E], types [B, E], valid [B, E]):
    sources a tuple of three int64 arrays, each kind's flat point indices (into its mask's B*N*L
    entries) in packed order, and order [P] the packed rows' indices into the kinds' rows joined.
    """
    b_count, n_count, a_len = agents_mask.shape
    m_count, m_len = map_mask.shape[1], map_mask.shape[2]
    h_len = ego_mask.shape[1]
    agent_valid = np.zeros((b_count, n_count), dtype=np.bool_)
    map_valid = np.zeros((b_count, m_count), dtype=np.bool_)
    ka = km = 0
    sizes = np.zeros(3, dtype=np.int64)
    for b in range(b_count):
        for h in range(h_len):
            sizes[0] += ego_mask[b, h]
        count, points = _mark_valid(agents_mask[b], agent_valid[b])
        ka = max(ka, count)
        sizes[1] += points
        count, points = _mark_valid(map_mask[b], map_valid[b])
        km = max(km, count)
        sizes[2] += points
    e_count = 1 + ka + km
    total = sizes[0] + sizes[1] + sizes[2]
    element = np.empty(total, dtype=np.int64)
    position = np.empty(total, dtype=np.int64)
    order = np.empty(total, dtype=np.int64)
    ego_src = np.empty(sizes[0], dtype=np.int64)
    agent_src = np.empty(sizes[1], dtype=np.int64)
    map_src = np.empty(sizes[2], dtype=np.int64)
    counts = np.zeros(b_count * e_count, dtype=np.int64)
    types = np.zeros((b_count, e_count), dtype=np.int64)
    valid = np.zeros((b_count, e_count), dtype=np.bool_)
    row = ie = ia = im = 0
    for b in range(b_count):
        base = b * e_count
        valid[b, 0] = True
        for h in range(h_len):
            if ego_mask[b, h]:
                element[row], position[row], order[row] = base, h, ie
                ego_src[ie] = b * h_len + h
                ie += 1
                row += 1
        slot = 1
        for n in range(n_count):
            if not agent_valid[b, n]:
                continue
            for h in range(a_len):
                if agents_mask[b, n, h]:
                    element[row], position[row], order[row] = base + slot, h, sizes[0] + ia
                    agent_src[ia] = (b * n_count + n) * a_len + h
                    ia += 1
                    row += 1
            types[b, slot], valid[b, slot] = agents_type[b, n] + agent_offset, True
            slot += 1
        slot = 1 + ka
        for m in range(m_count):
            if not map_valid[b, m]:
                continue
            for p in range(m_len):
                if map_mask[b, m, p]:
                    element[row], position[row], order[row] = base + slot, p, sizes[0] + sizes[1] + im
                    map_src[im] = (b * m_count + m) * m_len + p
                    im += 1
                    row += 1
            types[b, slot], valid[b, slot] = map_type[b, m] + map_offset, True
            slot += 1
    for r in range(total):
        counts[element[r]] += 1
    return (ego_src, agent_src, map_src), order, element, position, counts, types, valid


def encode_packed(
    data: tuple[np.ndarray, ...],
    sources: tuple[np.ndarray, ...],
    order: np.ndarray | None,
    inv_scales: tuple[np.ndarray, ...],
    weights: tuple[np.ndarray, ...],
    classes: tuple[int, ...],
) -> np.ndarray:
    """The point encoders on the packed rows, at inference: relu(W [x * inv_scale, 1]) per kind.

    Per kind (ego, agents, map): data [N, F] float32 every point of the Batch field, sources [n] int64
    the valid points to read (pack_indices), inv_scales [F] float32, weights [F' + 1, D] float32 the
    encoder's weight transposed with its bias as the last row, classes C (> 0: the first feature is
    a class index and its C one-hot columns come first). order [P] int64 (pack_indices) or None where
    the kinds' rows joined are already in element order. -> encoded [P, D] float32 in element order.

    It stands in for the padded-free torch encoder (scale, one-hot, one block matmul, ReLU): only the
    valid points' few features are read and each row costs F' x D multiply-adds, not the sum of every
    kind's F' (the block matmul's zeros); sums in another order, within float32 rounding (tests)."""
    total = sum(int(s.shape[0]) for s in sources)
    out = np.empty((total, weights[0].shape[1]), dtype=np.float32)
    if order is None:
        rows = np.arange(total, dtype=np.int64)
    else:
        rows = np.empty(total, dtype=np.int64)
        rows[order] = np.arange(total, dtype=np.int64)  # joined row -> packed row
    start = 0
    for x, src, inv, weight, c in zip(data, sources, inv_scales, weights, classes):
        n = int(src.shape[0])
        _encode_kind(x, src, rows[start : start + n], inv, weight, c, out)
        start += n
    return out


@njit(cache=True, fastmath=True)
def _encode_kind(data, src, rows, inv_scale, weight, classes, out):
    """out[rows[i]] = relu(bias + sum_f feature_f * weight[f]) of data[src[i]] (see encode_packed)."""
    width = out.shape[1]
    features = data.shape[1]
    bias = weight.shape[0] - 1
    first = 1 if classes > 0 else 0
    col = classes - first  # the weight row of feature f >= first is col + f
    for i in range(src.shape[0]):
        x = data[src[i]]
        o = out[rows[i]]
        for w in range(width):
            o[w] = weight[bias, w]
        if classes > 0:
            c = np.rint(x[0] * inv_scale[0])
            k = 0 if not c >= 0.0 else (classes - 1 if c > classes - 1 else int(c))
            for w in range(width):
                o[w] += weight[k, w]
        for f in range(first, features):
            v = x[f] * inv_scale[f]
            row = weight[col + f]
            for w in range(width):
                o[w] += v * row[w]
        for w in range(width):
            o[w] = max(o[w], np.float32(0.0))


def ego_attention(
    agg: np.ndarray,
    valid: np.ndarray,
    types: np.ndarray,
    folded: tuple[np.ndarray, ...],
    heads: int,
    eps: float,
) -> np.ndarray:
    """PlannerNet's descriptor and ego-query attention at inference, on the folded weights.

    agg [B, E, W] float32 the elements' GNN readouts, valid [B, E] bool (the ego always), types [B, E]
    int64; folded (PlannerNet.folded_attention): the query, key and value maps composed with the
    descriptor, their constant terms, the output map and the LayerNorm -> context [B, C] float32.

    With one query the descriptor's D-wide lift need not be computed per element: a head's score of
    element j is q_h . (A_k agg_j + c_k[t_j])_h = (A_k,h^T q_h) . agg_j + q_h . c_k[t_j]_h, and since
    its weights sum to 1 its output is A_v,h (sum_j a_hj agg_j) + c_v,h; so each element costs 2 x heads
    x W multiply-adds instead of three D x C matmuls' rows (the same algebra, summed in another order)."""
    out = np.empty((agg.shape[0], folded[6].shape[0]), dtype=np.float32)
    _ego_attention(agg, valid, types, *folded, heads, np.float32(eps), out)
    return out


@njit(cache=True, fastmath=True)
def _ego_attention(agg, valid, types, aq, cq, ak, ck, av, cv, wo, bo, gamma, beta, heads, eps, out):
    """See ego_attention. aq, ak, av [C, W]; cq, cv [C]; ck [types, C]; wo [C, C]; bo, gamma, beta [C].
    All heads are scored in one pass over the elements (each readout read once per pass, not once per
    head), and the key's constant term q_h . c_k[t]_h is computed once per type."""
    batch, elements, width = agg.shape
    c_dim = aq.shape[0]
    head = c_dim // heads
    scale = np.float32(1.0 / np.sqrt(head))
    zero = np.float32(0.0)
    q = np.empty(c_dim, dtype=np.float32)
    u = np.empty((heads, width), dtype=np.float32)
    kt = np.empty((ck.shape[0], heads), dtype=np.float32)
    scores = np.empty((elements, heads), dtype=np.float32)
    top = np.empty(heads, dtype=np.float32)
    norm = np.empty(heads, dtype=np.float32)
    mixed = np.empty((heads, width), dtype=np.float32)
    attended = np.empty(c_dim, dtype=np.float32)
    for b in range(batch):
        for c in range(c_dim):
            total = cq[c]
            for w in range(width):
                total += aq[c, w] * agg[b, 0, w]
            q[c] = total
        u[:] = zero
        for h in range(heads):
            for c in range(h * head, (h + 1) * head):
                for w in range(width):
                    u[h, w] += q[c] * ak[c, w]
        for t in range(ck.shape[0]):
            for h in range(heads):
                s = zero
                for c in range(h * head, (h + 1) * head):
                    s += q[c] * ck[t, c]
                kt[t, h] = s
        top[:] = -np.inf
        for j in range(elements):
            if not valid[b, j]:
                continue
            for h in range(heads):
                s = zero
                for w in range(width):
                    s += u[h, w] * agg[b, j, w]
                s = (s + kt[types[b, j], h]) * scale
                scores[j, h] = s
                top[h] = max(top[h], s)
        norm[:] = zero
        mixed[:] = zero
        for j in range(elements):
            if not valid[b, j]:
                continue
            for h in range(heads):
                a = np.exp(scores[j, h] - top[h])
                norm[h] += a
                for w in range(width):
                    mixed[h, w] += a * agg[b, j, w]
        for h in range(heads):  # the weights sum to 1: A_v (sum_j a_j agg_j) / norm + c_v
            inv = np.float32(1.0) / norm[h]
            for c in range(h * head, (h + 1) * head):
                total = zero
                for w in range(width):
                    total += av[c, w] * mixed[h, w]
                attended[c] = cv[c] + total * inv
        mean = zero
        for c in range(c_dim):
            total = bo[c] + q[c]
            for k in range(c_dim):
                total += wo[c, k] * attended[k]
            out[b, c] = total
            mean += total
        mean /= c_dim
        spread = zero
        for c in range(c_dim):
            d = out[b, c] - mean
            spread += d * d
        rstd = np.float32(1.0) / np.sqrt(spread / c_dim + eps)
        for c in range(c_dim):
            out[b, c] = (out[b, c] - mean) * rstd * gamma[c] + beta[c]


def head_plans(context: np.ndarray, head: tuple[np.ndarray, ...]) -> np.ndarray:
    """PlannerNet's head at inference: context [B, C] float32 -> (W2 relu(W1 c + b1) + b2) * scale, the
    [B, T * 3] raw outputs (x, y, yaw interleaved). head: W1 [D, C], b1 [D], W2 [T * 3, D], b2 [T * 3],
    scale [3] float32 (PlannerNet's Linear weights and OUTPUT_SCALE; eval mode, so no dropout)."""
    out = np.empty((context.shape[0], head[2].shape[0]), dtype=np.float32)
    _head(context, *head, out)
    return out


@njit(cache=True, fastmath=True)
def _head(context, w1, b1, w2, b2, scale, out):
    """See head_plans."""
    hidden = np.empty(w1.shape[0], dtype=np.float32)
    for b in range(context.shape[0]):
        c = context[b]
        for d in range(w1.shape[0]):
            total = b1[d]
            row = w1[d]
            for k in range(c.shape[0]):
                total += row[k] * c[k]
            hidden[d] = max(total, np.float32(0.0))
        for j in range(w2.shape[0]):
            total = b2[j]
            row = w2[j]
            for d in range(hidden.shape[0]):
                total += row[d] * hidden[d]
            out[b, j] = total * scale[j % 3]


@njit(cache=True)
def first_bad_type(mask, types, count):
    """mask [B, N, L] bool, types [B, N] int64 -> True where an element with a valid point has a type
    outside [0, count) (it would index past the type embedding)."""
    for b in range(mask.shape[0]):
        for n in range(mask.shape[1]):
            t = types[b, n]
            if 0 <= t < count:
                continue
            for i in range(mask.shape[2]):
                if mask[b, n, i]:
                    return True
    return False


def route_plans(residual: np.ndarray, ego_state: np.ndarray, path: np.ndarray, dt: float, cruise_speed: float,
                cruise_accel: float) -> np.ndarray:
    """boxplan.model.prior.apply_prior's `route` prior without bend limits, at inference: residual
    [B, T, 3] float32 (along, across, heading), ego_state [B, >= 1] (speed first), path [B, R >= 2, 2]
    -> plans [B, T, 3] float32. The same formulas (distance_profile, along_path), computed in float64
    and rounded once: they agree with the torch ops to float32 rounding (tests), except for a point
    within rounding of a path vertex, whose heading may be either segment's."""
    out = np.empty(residual.shape, dtype=np.float32)
    _route_plans(residual, np.ascontiguousarray(ego_state[:, 0], dtype=np.float64), path, float(dt),
                 float(cruise_speed), float(cruise_accel), out)
    return out


@njit(cache=True)
def _route_plans(residual, speed, path, dt, cruise_speed, cruise_accel, out):
    """See route_plans: distance_profile's speed (eased up toward cruise_speed at cruise_accel where
    slower, when cruise_speed > 0), then the point at s + along on the path (straight on past its
    ends), moved `across` to its left, heading the segment's plus `heading`."""
    batch, horizon = residual.shape[0], residual.shape[1]
    points = path.shape[1]
    arc = np.empty(points)
    tx = np.empty(points - 1)
    ty = np.empty(points - 1)
    for b in range(batch):
        arc[0] = 0.0
        for k in range(points - 1):
            dx = np.float64(path[b, k + 1, 0]) - np.float64(path[b, k, 0])
            dy = np.float64(path[b, k + 1, 1]) - np.float64(path[b, k, 1])
            length = max(np.sqrt(dx * dx + dy * dy), 1e-6)
            tx[k], ty[k] = dx / length, dy / length
            arc[k + 1] = arc[k] + length
        v = max(speed[b], 0.0)
        gap = max(cruise_speed - v, 0.0)
        t_up = gap / cruise_accel
        for t in range(horizon):
            time = (t + 1) * dt
            s = v * time
            if cruise_speed > 0:
                tu = min(time, t_up)
                s += 0.5 * cruise_accel * tu * tu + gap * (time - tu)
            s += residual[b, t, 0]
            # The segment: how many of the inner vertices arc[1..R-2] lie at or before s (as
            # torch.searchsorted(..., right=True)).
            i = np.searchsorted(arc[1 : points - 1], s, side="right")
            along = s - arc[i]
            across = np.float64(residual[b, t, 1])
            out[b, t, 0] = path[b, i, 0] + along * tx[i] - across * ty[i]
            out[b, t, 1] = path[b, i, 1] + along * ty[i] + across * tx[i]
            out[b, t, 2] = np.arctan2(ty[i], tx[i]) + residual[b, t, 2]


@njit(cache=True)
def segment_starts(counts, position):
    """counts [R] rows per element, position [P] -> (starts [R + 1], element r's rows starts[r]:starts[r + 1];
    L, one past the largest point index, 0 without rows)."""
    starts = np.empty(counts.shape[0] + 1, dtype=np.int64)
    starts[0] = 0
    for r in range(counts.shape[0]):
        starts[r + 1] = starts[r] + counts[r]
    length = 0
    for i in range(position.shape[0]):
        length = max(length, position[i] + 1)
    return starts, length
