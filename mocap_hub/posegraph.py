"""Rigid registration and the sensor pose graph behind runtime calibration (pure numpy/scipy).

- `kabsch`: weighted rigid registration, batched over sensor pairs, with an optional direction prior (the level
  prior: each sensor's measured up axis). scipy's `Rotation.align_vectors` solves the same problem for one pair; it
  is the reference the tests check this against, but it is not vectorised over pairs, and the calibrator solves up
  to dozens of pairs per call.
- `pair_moments`, `kabsch_from_moments`, `residual_ss_from_moments`: the same registration from the weighted
  moments of the correspondences (28 numbers per pair and frame), computed for every sensor pair of a frame at once
  by a few matrix products (`edge_moments`: for chosen pairs only, by small batched products), so a sliding window
  is a sum of per-frame moments and a window solve costs the same whatever the number of joints, frames and people
  under it.
- `solve_pose_graph`: world poses of every sensor from pairwise relative poses: a shortest-path spanning tree from
  the fixed sensors (edge cost = 1 / information) for the initial guess, then chordal L2 rotation averaging and
  linear least-squares translations over all edges, so loops of co-observing sensors share out their errors.

Transform convention: T_i_from_j maps points in sensor j's frame to sensor i's: p_i = R_ij p_j + t_ij.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt
from scipy import linalg as scipy_linalg
from scipy import sparse

FloatArray = npt.NDArray[np.float64]

_EYE3 = np.eye(3)
_EYE3.setflags(write=False)
#: solve_pose_graph's sparse forms past this many free nodes
_LARGE_GRAPH = 10


def kabsch(
    source_m: FloatArray,
    target_m: FloatArray,
    weight: FloatArray,
    prior_source: FloatArray | None = None,
    prior_target: FloatArray | None = None,
    prior_weight: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Weighted rigid registration of point sets, batched over B problems.

    source_m, target_m: (B, N, 3) metres (entries with weight 0 may be NaN); weight: (B, N) >= 0, each problem
    with a positive total. prior_source, prior_target: (B, 3) unit directions that should also align (the level
    prior: the up axis in each frame), prior_weight: (B,) their weight in the same units as `weight` times m^2.
    Returns R (B, 3, 3) and t (B, 3) minimising sum w |R x + t - y|^2 + prior_weight |R u_x - u_y|^2.
    """
    w = np.asarray(weight, dtype=np.float64)
    used = (w > 0)[..., None]
    x = np.where(used, source_m, 0.0)
    y = np.where(used, target_m, 0.0)
    wx = w[..., None] * x
    moments = np.zeros((len(w), MOMENT_SIZE))
    moments[:, _W] = w.sum(axis=-1)
    moments[:, _SX] = wx.sum(axis=1)
    moments[:, _SY] = (w[..., None] * y).sum(axis=1)
    moments[:, _SXY] = (np.swapaxes(wx, 1, 2) @ y).reshape(len(w), 9)
    return kabsch_from_moments(moments, prior_source, prior_target, prior_weight)


#: the moments of a weighted correspondence set {(w, x, y)}, on the last axis: sum w, sum w^2, sum w x (3),
#: sum w y (3), sum w x y^T (3x3 row-major), sum w x x^T (3x3), sum w |y|^2, sum w |x|^2
MOMENT_SIZE = 28
_W, _W2, _SX, _SY, _SXY, _SXX, _SYY, _SXX_TRACE = 0, 1, slice(2, 5), slice(5, 8), slice(8, 17), slice(17, 26), 26, 27


def pair_moments(
    target_m: FloatArray, target_weight: FloatArray, source_m: FloatArray, source_weight: FloatArray,
    second_moment: bool = True,
) -> FloatArray:
    """(S, S, MOMENT_SIZE) the correspondence moments of every ordered pair of S point sets, by matrix products.

    target_m, source_m: (S, N, 3) metres, zero where the weight is 0 (no NaN); target_weight, source_weight:
    (S, N) >= 0. Pair (i, j) matches target_m[i, n] with source_m[j, n] at weight target_weight[i, n] *
    source_weight[j, n] (the product: separable, so every pair comes from one product of (S, N) by (N, S) arrays).
    second_moment=False leaves sum w^2 and sum w x x^T at zero (the residual test does not need them).
    """
    n_sets, n_points = target_weight.shape
    wt, ws = target_weight, source_weight
    wx = ws[..., None] * source_m  # (S, N, 3)
    wy = wt[..., None] * target_m
    out = np.zeros((n_sets, n_sets, MOMENT_SIZE))
    out[..., _W] = wt @ ws.T
    # [i, j] = sum_n wt[i, n] (ws x)[j, n]: one (S, N) by (N, 3S) product; the target sums the other way round
    out[..., _SX] = (wt @ wx.transpose(1, 0, 2).reshape(n_points, 3 * n_sets)).reshape(n_sets, n_sets, 3)
    out[..., _SY] = (ws @ wy.transpose(1, 0, 2).reshape(n_points, 3 * n_sets)).reshape(n_sets, n_sets, 3).swapaxes(0, 1)
    cross = wy.transpose(0, 2, 1).reshape(3 * n_sets, n_points) @ wx.transpose(1, 0, 2).reshape(n_points, 3 * n_sets)
    out[..., _SXY] = cross.reshape(n_sets, 3, n_sets, 3).transpose(0, 2, 3, 1).reshape(n_sets, n_sets, 9)
    out[..., _SYY] = (wt * (target_m * target_m).sum(-1)) @ ws.T
    out[..., _SXX_TRACE] = wt @ (ws * (source_m * source_m).sum(-1)).T
    if second_moment:
        out[..., _W2] = (wt * wt) @ (ws * ws).T
        wxx = (wx[..., :, None] * source_m[..., None, :]).reshape(n_sets, n_points, 9)
        out[..., _SXX] = (wt @ wxx.transpose(1, 0, 2).reshape(n_points, 9 * n_sets)).reshape(n_sets, n_sets, 9)
    return out


def _buffer(workspace: dict[str, FloatArray] | None, name: str, shape: tuple[int, ...]) -> FloatArray:
    """A float64 scratch array of this shape, kept in the caller's workspace between calls (None: a new one)."""
    if workspace is None:
        return np.empty(shape)
    array = workspace.get(name)
    if array is None or array.shape != shape:
        array = workspace[name] = np.empty(shape)
    return array


def edge_moments(
    target_m: FloatArray, target_weight: FloatArray, source_m: FloatArray, source_weight: FloatArray,
    target: npt.NDArray[np.intp], source: npt.NDArray[np.intp], workspace: dict[str, FloatArray] | None = None,
) -> FloatArray:
    """(E, MOMENT_SIZE) pair_moments of the E pairs (target[e], source[e]) only, with every moment (second ones too).

    target_m: (S, N, 3), source_m: (M, N, 3) metres, zero where the weight is 0; target_weight (S, N), source_weight
    (M, N) >= 0; target, source: (E,) indices into them. The same sums as pair_moments (to rounding), pair by pair:
    per-point features of each set are made once, gathered per pair and summed by small batched products, so the
    cost follows E, not S x M (the calibrator stores a subset of the pairs of many sensors), and no product is big
    enough for the BLAS to spread over threads (which on a loaded machine costs more than it saves). workspace: a
    dict the caller keeps, in which the scratch arrays (a few MB with many sensors and people) are reused from call
    to call: fresh ones that size come straight from the system, and first touching their pages costs more than
    the sums (0.5 ms a call at 32 sensors and 4 people).
    """
    # only the sets some pair uses, when fewer pairs than sets (a budget of the pairs of many sensors)
    used_sources: slice | npt.NDArray[np.intp] = slice(None)
    used_targets: slice | npt.NDArray[np.intp] = slice(None)
    if len(source) < len(source_weight):
        used_sources, source = np.unique(source, return_inverse=True)
    if len(target) < len(target_weight):
        used_targets, target = np.unique(target, return_inverse=True)
    wt, ws = target_weight[used_targets], source_weight[used_sources]
    n_sets, n_points = wt.shape
    n_sources = len(ws)
    # per set and point, as rows of N (each made by one contiguous operation): for the sources w, w x, w x x^T
    # (its 6 distinct entries), w^2; for the targets w, w y, w |y|^2, w^2
    x = np.ascontiguousarray(source_m[used_sources].transpose(0, 2, 1))  # (M, 3, N)
    source_features = _buffer(workspace, "source_features", (n_sources, 11, n_points))
    source_features[:, 0] = ws
    wx = np.multiply(ws[:, None, :], x, out=source_features[:, 1:4])
    np.multiply(wx[:, _SYM_ROW], x[:, _SYM_COLUMN], out=source_features[:, 4:10])
    np.multiply(ws, ws, out=source_features[:, 10])
    y = np.ascontiguousarray(target_m[used_targets].transpose(0, 2, 1))  # (S, 3, N)
    target_features = _buffer(workspace, "target_features", (n_sets, 6, n_points))
    target_features[:, 0] = wt
    wy = np.multiply(wt[:, None, :], y, out=target_features[:, 1:4])
    np.einsum("scn,scn->sn", wy, y, out=target_features[:, 4])
    np.multiply(wt, wt, out=target_features[:, 5])
    # every product of a source feature by a target feature, summed over the points: (E, 11, 6)
    n_pairs = len(target)
    gathered_source = np.take(source_features, source, axis=0, mode="clip",  # (mode raise buffers the out)
                              out=_buffer(workspace, "source", (n_pairs, 11, n_points)))
    gathered_target = np.take(target_features, target, axis=0, mode="clip",
                              out=_buffer(workspace, "target", (n_pairs, 6, n_points)))
    sums = np.matmul(gathered_source, gathered_target.transpose(0, 2, 1), out=_buffer(workspace, "sums", (n_pairs, 11, 6)))
    # every moment but the last is one of the sums (_MOMENT_OF_SUMS); the last, sum w |x|^2, is x x^T's trace
    out = np.take(sums.reshape(n_pairs, 66), _MOMENT_OF_SUMS, axis=1)
    out[:, _SXX_TRACE] = sums[:, 4, 0] + sums[:, 7, 0] + sums[:, 9, 0]
    return out


#: the distinct entries (row, column) of a symmetric 3x3 matrix, and each of its 9 entries (row-major) among them,
#: offset to edge_moments' source features
_SYM_ROW = np.array([0, 0, 0, 1, 1, 2])
_SYM_COLUMN = np.array([0, 1, 2, 1, 2, 2])
_SYM_OF_3X3 = 4 + np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])
#: where each moment is among edge_moments' (11, 6) sums of source by target features, flattened (the last,
#: sum w |x|^2, is filled in apart)
_MOMENT_OF_SUMS = np.empty(MOMENT_SIZE, dtype=np.intp)
_MOMENT_OF_SUMS[_W], _MOMENT_OF_SUMS[_W2] = 0, 10 * 6 + 5
_MOMENT_OF_SUMS[_SX] = np.arange(1, 4) * 6
_MOMENT_OF_SUMS[_SY] = np.arange(1, 4)
_MOMENT_OF_SUMS[_SXY] = (np.arange(1, 4)[:, None] * 6 + np.arange(1, 4)[None, :]).ravel()  # sum w x_c y_d at [c, d]
_MOMENT_OF_SUMS[_SXX] = _SYM_OF_3X3 * 6
_MOMENT_OF_SUMS[_SYY] = 4
_MOMENT_OF_SUMS[_SXX_TRACE] = 0


def kabsch_from_moments(
    moments: FloatArray,
    prior_source: FloatArray | None = None,
    prior_target: FloatArray | None = None,
    prior_weight: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Weighted rigid registration from correspondence moments (B, MOMENT_SIZE), each with a positive sum w.

    prior_source, prior_target: (B, 3), prior_weight: (B,) as in kabsch. Returns R (B, 3, 3), t (B, 3).
    """
    total = moments[:, _W]
    centre_x = moments[:, _SX] / total[:, None]
    centre_y = moments[:, _SY] / total[:, None]
    # sum w (x - cx)(y - cy)^T = sum w x y^T - W cx cy^T
    cross = moments[:, _SXY].reshape(-1, 3, 3) - total[:, None, None] * centre_x[:, :, None] * centre_y[:, None, :]
    if prior_source is not None and prior_target is not None and prior_weight is not None:
        cross = cross + prior_weight[:, None, None] * prior_source[:, :, None] * prior_target[:, None, :]
    u, _, vt = np.linalg.svd(cross)
    v = vt.swapaxes(-1, -2)
    ut = u.swapaxes(-1, -2)
    d = np.sign(np.linalg.det(v @ ut))
    d = np.where(d == 0, 1.0, d)
    v = v.copy()
    v[..., :, 2] *= d[:, None]
    rotation = v @ ut
    translation = centre_y - (rotation @ centre_x[:, :, None])[..., 0]
    return rotation, translation


def best_fit_ss_from_moments(moments: FloatArray) -> FloatArray:
    """(B,) sum w |R x + t - y|^2 (m^2) of the best rigid fit of each correspondence set (B, MOMENT_SIZE), from the
    singular values of the centred cross-covariance alone (no rotation is formed): the centred spreads of x and y
    minus twice (s1 + s2 + sign(det) s3)."""
    total = np.maximum(moments[:, _W], 1e-12)
    sum_x, sum_y = moments[:, _SX], moments[:, _SY]
    cross = moments[:, _SXY].reshape(-1, 3, 3) - sum_x[:, :, None] * sum_y[:, None, :] / total[:, None, None]
    spread_x = moments[:, _SXX_TRACE] - np.add.reduce(sum_x * sum_x, axis=-1) / total
    spread_y = moments[:, _SYY] - np.add.reduce(sum_y * sum_y, axis=-1) / total
    singular = np.linalg.svd(cross, compute_uv=False)
    sign = np.where(np.linalg.det(cross) < 0, -1.0, 1.0)
    return np.maximum(spread_x + spread_y - 2.0 * (singular[:, 0] + singular[:, 1] + sign * singular[:, 2]), 0.0)


def residual_ss_from_moments(moments: FloatArray, rotation: FloatArray, translation: FloatArray) -> FloatArray:
    """(...) sum w |R x + t - y|^2 (m^2) of correspondence moments (..., MOMENT_SIZE) under R (..., 3, 3), t (..., 3).

    Expanded: sum w |x|^2 + sum w |y|^2 + W |t|^2 + 2 t.(R sum w x) - 2 t.(sum w y) - 2 tr(R sum w x y^T);
    clipped at 0 (the expansion cancels to rounding when the fit is exact)."""
    sum_x = moments[..., _SX]
    rotated_sum_x = (rotation @ sum_x[..., None])[..., 0]
    cross = moments[..., _SXY].reshape(*moments.shape[:-1], 3, 3)
    # tr(R C) with C = sum w x y^T: sum_dc R_dc C_cd
    trace = np.add.reduce(rotation * cross.swapaxes(-1, -2), axis=(-1, -2))
    ss = (
        moments[..., _SXX_TRACE] + moments[..., _SYY] + moments[..., _W] * np.add.reduce(translation * translation, axis=-1)
        + 2.0 * np.add.reduce(translation * (rotated_sum_x - moments[..., _SY]), axis=-1) - 2.0 * trace
    )
    return np.maximum(ss, 0.0)


def residual_coefficients(rotation: FloatArray, translation: FloatArray) -> FloatArray:
    """(B, MOMENT_SIZE) c such that moments . c is residual_ss_from_moments (before its clip at 0) under R (B, 3, 3),
    t (B, 3): the residual is linear in the moments, so one product gives it for every frame of a window."""
    out = np.zeros((len(rotation), MOMENT_SIZE))
    out[:, _W] = np.add.reduce(translation * translation, axis=-1)
    out[:, _SX] = 2.0 * (rotation.swapaxes(-1, -2) @ translation[:, :, None])[..., 0]  # t.(R sx) = (R^T t).sx
    out[:, _SY] = -2.0 * translation
    out[:, _SXY] = -2.0 * rotation.swapaxes(-1, -2).reshape(-1, 9)  # tr(R C) = sum R_dc C_cd
    out[:, _SYY] = 1.0
    out[:, _SXX_TRACE] = 1.0
    return out


def rotation_information_from_moments(moments: FloatArray, correlation_factor: float = 1.0) -> FloatArray:
    """(B, 3, 3) sum w~ (|xc|^2 I - xc xc^T) times n_eff, the shape part of a registration's rotation information.

    moments: (B, MOMENT_SIZE) with second moments. w~ = w / sum w, xc the source points about their weighted
    centre, n_eff = (sum w)^2 / sum w^2 / correlation_factor. Divide by the per-axis noise variance (m^2) for the
    information about a small rotation (1 / rad^2)."""
    total = np.maximum(moments[:, _W], 1e-12)
    centre = moments[:, _SX] / total[:, None]
    second = moments[:, _SXX].reshape(-1, 3, 3) / total[:, None, None] - centre[:, :, None] * centre[:, None, :]
    spread = (second[:, 0, 0] + second[:, 1, 1] + second[:, 2, 2])[:, None, None] * _EYE3 - second
    n_eff = total**2 / np.maximum(moments[:, _W2], 1e-12) / correlation_factor
    return n_eff[:, None, None] * spread


def rotation_angle_rad(m: FloatArray) -> FloatArray:
    """(...) the rotation angle of rotation matrices (..., 3, 3), from the trace."""
    cos = 0.5 * (m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2] - 1.0)
    return np.arccos(np.minimum(np.maximum(cos, -1.0), 1.0))  # (np.clip, without its Python wrapper)


def rotvec_from_matrix(m: FloatArray) -> FloatArray:
    """(..., 3) rotation vectors of rotation matrices (..., 3, 3); exact below 179 degrees (ambiguous at 180)."""
    angle = rotation_angle_rad(m)
    axis = np.empty((*m.shape[:-2], 3))
    np.subtract(m[..., 2, 1], m[..., 1, 2], out=axis[..., 0])
    np.subtract(m[..., 0, 2], m[..., 2, 0], out=axis[..., 1])
    np.subtract(m[..., 1, 0], m[..., 0, 1], out=axis[..., 2])
    sin = np.sin(angle)
    scale = np.divide(angle, 2.0 * sin, out=np.full_like(angle, 0.5), where=sin > 1e-9)
    return axis * scale[..., None]


def matrix_from_rotvec(v: FloatArray) -> FloatArray:
    """(..., 3, 3) rotation matrices of rotation vectors (..., 3) (Rodrigues)."""
    angle = np.sqrt(np.add.reduce(v * v, axis=-1))
    axis = np.divide(v, angle[..., None], out=np.zeros_like(v), where=angle[..., None] > 1e-12)
    # the cross-product matrix of the axis
    k = np.zeros((*v.shape[:-1], 3, 3))
    k[..., 2, 1], k[..., 0, 2], k[..., 1, 0] = axis[..., 0], axis[..., 1], axis[..., 2]
    k[..., 1, 2], k[..., 2, 0], k[..., 0, 1] = -axis[..., 0], -axis[..., 1], -axis[..., 2]
    sin, cos = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return _EYE3 + sin * k + (1.0 - cos) * (k @ k)


def project_to_rotation(m: FloatArray) -> FloatArray:
    """The nearest rotation to each 3x3 matrix (..., 3, 3), by SVD."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def solve_pose_graph(
    n_nodes: int,
    edge_i: npt.NDArray[np.intp],
    edge_j: npt.NDArray[np.intp],
    rotation_ij: FloatArray,
    translation_ij: FloatArray,
    information: FloatArray,
    fixed: Mapping[int, FloatArray],
    averaging_iterations: int = 5,
) -> tuple[FloatArray, npt.NDArray[np.bool_], npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """World poses of graph nodes from relative poses.

    edge_i, edge_j: (E,) node indices; rotation_ij (E, 3, 3), translation_ij (E, 3): T_i_from_j per edge;
    information: (E,) > 0, how much each edge is trusted (about 1 / variance). fixed: node -> world_from_node (4, 4)
    for the nodes that define the world (at least one).
    Returns world_from_node (n_nodes, 4, 4) (NaN where unreached), reached (n_nodes,) bool, parent (n_nodes,)
    the tree neighbour each node was first reached through (-1 for fixed and unreached nodes), and parent_edge
    (n_nodes,) the edge index of that link (-1 likewise).
    """
    poses = np.full((n_nodes, 4, 4), np.nan)
    reached = np.zeros(n_nodes, dtype=bool)
    parent = np.full(n_nodes, -1, dtype=np.intp)
    parent_edge = np.full(n_nodes, -1, dtype=np.intp)
    fixed_ids = np.array(sorted(fixed), dtype=np.intp)
    for k in fixed_ids:
        poses[k] = fixed[int(k)]
        reached[k] = True
    n_edges = len(edge_i)
    if n_edges == 0 or len(fixed_ids) == 0:
        return poses, reached, parent, parent_edge

    # Spanning tree: shortest paths from the fixed set, cost 1 / information (variances add along a chain).
    # Bellman-Ford relaxations, vectorised over edges: the trees here are a few hops deep, so few sweeps run.
    cost = 1.0 / np.maximum(information, 1e-12)
    distance = np.full(n_nodes, np.inf)
    distance[fixed_ids] = 0.0
    via_edge = np.full(n_nodes, -1, dtype=np.intp)
    ends = np.concatenate([edge_j, edge_i])  # each edge relaxes both ways
    starts = np.concatenate([edge_i, edge_j])
    both_cost = np.concatenate([cost, cost])
    edge_of = np.concatenate([np.arange(n_edges), np.arange(n_edges)])
    for _ in range(n_nodes):
        candidate = distance[starts] + both_cost
        better = candidate < distance[ends]
        if not better.any():
            break
        # the best candidate per end node wins
        order = np.lexsort((candidate[better], ends[better]))
        ends_b, cand_b, edge_b = ends[better][order], candidate[better][order], edge_of[better][order]
        first = np.ones(len(ends_b), dtype=bool)
        first[1:] = ends_b[1:] != ends_b[:-1]
        distance[ends_b[first]] = cand_b[first]
        via_edge[ends_b[first]] = edge_b[first]
    # Compose the tree level by level (parents first), every node of a level at once.
    has_path = np.isfinite(distance) & ~reached
    parent_of = np.where(
        via_edge >= 0, np.where(edge_j[np.maximum(via_edge, 0)] == np.arange(n_nodes),
                                edge_i[np.maximum(via_edge, 0)], edge_j[np.maximum(via_edge, 0)]), -1
    )
    for _ in range(n_nodes):
        level = np.flatnonzero(has_path & ~reached & reached[np.maximum(parent_of, 0)] & (parent_of >= 0))
        if len(level) == 0:
            break
        e, p = via_edge[level], parent_of[level]
        r, t = rotation_ij[e], translation_ij[e]
        # edge e maps j -> i; walking from p to node uses it forwards (p = i) or inverted (p = j)
        forwards = edge_i[e] == p
        r_link = np.where(forwards[:, None, None], r, np.swapaxes(r, -1, -2))
        t_link = np.where(forwards[:, None], t, -(np.swapaxes(r, -1, -2) @ t[:, :, None])[..., 0])
        link = np.zeros((len(level), 4, 4))
        link[:, :3, :3], link[:, :3, 3], link[:, 3, 3] = r_link, t_link, 1.0
        poses[level] = poses[p] @ link
        reached[level] = True
        parent[level] = p
        parent_edge[level] = e

    use = reached[edge_i] & reached[edge_j]
    free = reached.copy()
    free[fixed_ids] = False
    if not free.any() or use.sum() <= free.sum():  # a tree (no loops): nothing to average
        return poses, reached, parent, parent_edge

    ei, ej, r_ij, t_ij_all, info = edge_i[use], edge_j[use], rotation_ij[use], translation_ij[use], information[use]
    rotations = poses[:, :3, :3].copy()
    rotations[~reached] = np.eye(3)
    free_ids = np.flatnonzero(free)
    # Many sensors: the sums per node by a sparse product and the translations from the normal equations (a
    # graph Laplacian, free x free) rather than np.add.at and a dense (edges x free) least squares, which with
    # 32 sensors and every pair co-observing cost 2 ms single-threaded and 50 ms with the BLAS's threads on the
    # loaded machine.
    # A handful of sensors keep the dense forms (the same solution to rounding).
    large = len(free_ids) > _LARGE_GRAPH
    if large:
        edge_index = np.arange(len(ei))
        to_j = sparse.csr_array((info, (ej, edge_index)), shape=(n_nodes, len(ei)))
        to_i = sparse.csr_array((info, (ei, edge_index)), shape=(n_nodes, len(ei)))
    for _ in range(averaging_iterations):  # Jacobi sweeps of chordal rotation averaging
        # R_j = R_i R_ij and R_i = R_j R_ij^T: weighted sums of each node's neighbour predictions
        if large:
            total = (to_j @ (rotations[ei] @ r_ij).reshape(-1, 9) + to_i @ (rotations[ej] @ r_ij.swapaxes(-1, -2))
                     .reshape(-1, 9)).reshape(n_nodes, 3, 3)
        else:
            total = np.zeros((n_nodes, 3, 3))
            np.add.at(total, ej, info[:, None, None] * (rotations[ei] @ r_ij))
            np.add.at(total, ei, info[:, None, None] * (rotations[ej] @ np.swapaxes(r_ij, -1, -2)))
        updated = project_to_rotation(total[free])
        rotations[free] = updated

    # Translations: t_j - t_i = R_i t_ij on every edge, weighted least squares with the fixed nodes known.
    column = np.full(n_nodes, -1, dtype=np.intp)
    column[free_ids] = np.arange(len(free_ids))
    rhs = np.einsum("eab,eb->ea", rotations[ei], t_ij_all)
    known = poses[:, :3, 3]
    solution = None
    if large:
        # x_j - x_i = rhs_e, the fixed ends moved to the right: the normal equations (A^T W A) x = A^T W rhs, A the
        # signed incidence; A^T W A is a graph Laplacian, positive definite as every free node is reached from a
        # fixed one, so Cholesky (LAPACK's LU, threaded, cost 28 ms for 127 sensors on the loaded machine)
        n_free = len(free_ids)
        ci, cj = column[ei], column[ej]
        for end, col, sign in ((ej, cj, 1.0), (ei, ci, -1.0)):
            fixed_end = col < 0
            rhs[fixed_end] -= sign * known[end[fixed_end]]
        fi, fj = ci >= 0, cj >= 0
        both_free = fi & fj
        index = np.concatenate([cj[fj] * (n_free + 1), ci[fi] * (n_free + 1), cj[both_free] * n_free + ci[both_free],
                                ci[both_free] * n_free + cj[both_free]])
        value = np.concatenate([info[fj], info[fi], -info[both_free], -info[both_free]])
        laplacian = np.bincount(index, value, minlength=n_free * n_free).reshape(n_free, n_free)
        weighted_rhs = info[:, None] * rhs
        to_free = np.concatenate([cj[fj], ci[fi]])
        moved = np.concatenate([weighted_rhs[fj], -weighted_rhs[fi]])
        gradient = np.stack([np.bincount(to_free, moved[:, k], minlength=n_free) for k in range(3)], axis=-1)
        try:
            solution = scipy_linalg.cho_solve(scipy_linalg.cho_factor(laplacian), gradient)
        except np.linalg.LinAlgError:  # (not reached from the fixed set after all: the least squares below)
            rhs = np.einsum("eab,eb->ea", rotations[ei], t_ij_all)
    if solution is None:
        incidence = np.zeros((len(ei), len(free_ids)))
        rows = np.arange(len(ei))
        for end, sign in ((ej, 1.0), (ei, -1.0)):
            is_free = column[end] >= 0
            incidence[rows[is_free], column[end][is_free]] += sign
            rhs[~is_free] -= sign * known[end[~is_free]]
        sqrt_info = np.sqrt(info)[:, None]
        solution, *_ = np.linalg.lstsq(incidence * sqrt_info, rhs * sqrt_info, rcond=None)
    poses[free_ids, :3, :3] = rotations[free_ids]
    poses[free_ids, :3, 3] = solution
    return poses, reached, parent, parent_edge
