"""Smooth per-frame log-scale fields: the low-dimensional model of a depth prior's error.

A monocular depth network is wrong in structure: a smooth low-frequency scale error across
the image, different in every frame (docs/reconstruction.md, "Structured depth priors"). Its
correction here is a log-scale field per frame on a coarse ``(gh, gw)`` grid of nodes spanning
the image, bilinear between nodes (node ``(i, j)`` at pixel ``x = j (W - 1) / (gw - 1)``,
``y = i (H - 1) / (gh - 1)``): ``depth_t = prior_t x exp(field_t)``. Static BA solves a coarse
field jointly with the cameras and points (``static_ba``); dense depth fits a finer one to the
solved static points (:func:`fit_fields`, ``nonrigid_ba``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.linalg


def grid_for_spacing(H: int, W: int, spacing_px: float, *, min_nodes: int = 3, max_nodes: int = 24) -> tuple[int, int]:
    """Rows and columns of nodes ``(gh, gw)`` about ``spacing_px`` pixels apart over an (H, W) image."""
    def nodes(n):
        return int(np.clip(round((n - 1) / max(spacing_px, 1.0)) + 1, min_nodes, max_nodes))
    return nodes(H), nodes(W)


def bilinear_weights(uv: np.ndarray, H: int, W: int, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (n, 4) int64 (row-major index ``i gw + j`` within a frame) and bilinear weights
    (n, 4) float64 of the pixels ``uv`` (n, 2) ``(u, v)``; pixels outside the image are clamped."""
    gh, gw = grid
    gx = np.clip(np.asarray(uv[:, 0], np.float64) / max(W - 1, 1), 0, 1) * (gw - 1)
    gy = np.clip(np.asarray(uv[:, 1], np.float64) / max(H - 1, 1), 0, 1) * (gh - 1)
    j0 = np.minimum(gx.astype(np.int64), gw - 2)
    i0 = np.minimum(gy.astype(np.int64), gh - 2)
    fx, fy = gx - j0, gy - i0
    a = i0 * gw + j0
    nodes = np.stack([a, a + 1, a + gw, a + gw + 1], 1)
    weights = np.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], 1)
    return nodes, weights


def neighbour_pairs(num_frames: int, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Node pairs ``(spatial (E, 2), temporal (F, 2))`` into the flat (T gh gw) node vector:
    horizontally and vertically adjacent nodes of a frame, and the same node in consecutive frames."""
    gh, gw = grid
    idx = np.arange(gh * gw).reshape(gh, gw)
    frame = np.concatenate([np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1),
                            np.stack([idx[:-1].ravel(), idx[1:].ravel()], 1)])
    offsets = (np.arange(num_frames) * gh * gw)[:, None, None]
    spatial = (frame[None] + offsets).reshape(-1, 2)
    flat = np.arange((num_frames - 1) * gh * gw)
    return spatial, np.stack([flat, flat + gh * gw], 1)


def fit_fields(samples, H: int, W: int, grid: tuple[int, int], *, smoothness: float, temporal: float,
               prior_weight: float = 1e-3, loss_scale: float | None = None, iterations: int = 3,
               point_offsets: bool = False) -> np.ndarray:
    """Per-frame fields (T, gh, gw) fitted to scattered log-scale samples.

    Minimises ``sum_i w_i (f_t(uv_i) [+ a_p(i)] - s_i)^2 + smoothness^2 sum (f_a - f_b)^2`` over
    adjacent nodes of a frame ``+ temporal^2 sum (f_t - f_t+1)^2`` over frames ``+ prior_weight^2
    sum f^2`` (a frame or region without samples follows its neighbours, then 0), with a Huber
    loss at ``loss_scale`` (log units; None: least squares) by reweighting, ``iterations`` times.

    With ``point_offsets`` every sample's point ``p(i)`` (the 4th entry of the samples) has a free
    offset ``a_p``, solved with the fields (:class:`_PointOffsets`). A static point's own depth
    error (a focal-length error, the depth anchor, a poor triangulation) is nearly the same in
    every frame that sees it, while a monocular prior's error changes between frames: the
    offsets take the first, the fields the second, so the points' systematic errors stay out of
    the depth. What a field cannot then recover is a pattern that follows every point through
    all the frames that see it (above all a constant: the video's scale stays the prior's); a
    slow drift of the prior in time is found through tracks that start and end at different
    frames.

    Args:
        samples: per frame t, ``(uv (n, 2) pixels, log scale (n,))`` or ``(uv, log scale, weight (n,))``
            [``+ (point (n,) int)``, needed by ``point_offsets``].
    """
    gh, gw = grid
    T, G = len(samples), gh * gw
    rows, cols, vals, target, base, point, frame = [], [], [], [], [], [], []
    n = 0
    for t, sample in enumerate(samples):
        uv, s = sample[0], np.asarray(sample[1], np.float64)
        if len(s) == 0:
            continue
        nodes, w = bilinear_weights(uv, H, W, grid)
        rows.append(np.repeat(np.arange(n, n + len(s)), 4)), cols.append((nodes + t * G).ravel()), vals.append(w.ravel())
        target.append(s), base.append(np.asarray(sample[2], np.float64) if len(sample) > 2 else np.ones(len(s)))
        if point_offsets:
            point.append(np.asarray(sample[3], np.int64)), frame.append(np.full(len(s), t))
        n += len(s)
    if n == 0:
        return np.zeros((T, gh, gw))
    A = scipy.sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, T * G))
    s, base = np.concatenate(target), np.concatenate(base)
    spatial, temporal_pairs = neighbour_pairs(T, grid)
    pairs = np.concatenate([spatial, temporal_pairs])
    scale = np.r_[np.full(len(spatial), smoothness), np.full(len(temporal_pairs), temporal)]
    e = np.arange(len(pairs))
    D = scipy.sparse.csr_matrix((np.r_[scale, -scale], (np.r_[e, e], np.r_[pairs[:, 0], pairs[:, 1]])), shape=(len(pairs), T * G))
    regular = (D.T @ D + prior_weight**2 * scipy.sparse.identity(T * G)).tocsc()
    offsets = _PointOffsets(np.concatenate(point), np.concatenate(frame), T, G) if point_offsets else None
    from threadpoolctl import threadpool_limits

    w, f, inverse = base, np.zeros(T * G), None
    for _ in range(iterations if loss_scale else 1):
        Aw = A.T.multiply(w).tocsr()
        with threadpool_limits(1):  # BLAS thread pools spin against each other on few cores (see solver)
            if offsets is None:
                M = (Aw @ A + regular).tocsr()
                inverse = _frame_blocks_inverse(M, G) if inverse is None else inverse
                f = _solve_frames(M, Aw @ s, inverse, f, rtol=1e-10)
            else:
                inverse = offsets.preconditioner(A, w, regular) if inverse is None else inverse
                f = _solve_frames(offsets.normal_operator(A, Aw, w, regular), Aw @ offsets.centre(s, w), inverse, f,
                                  rtol=_OFFSETS_RTOL)
        if loss_scale:
            r = A @ f - s
            r = np.abs(offsets.centre(r, w) if offsets is not None else r)
            w = base * np.where(r <= loss_scale, 1.0, loss_scale / np.maximum(r, 1e-12))
    return f.reshape(T, gh, gw)


#: Relative tolerance of the conjugate gradients with point offsets: they leave slow modes (smooth
#: patterns that nearly follow the tracks, which the data barely determine); on the 50-frame
#: 436 x 1024 benchmark clip 1e-4 gave the static AbsRel of 1e-6 (0.0124) in a third of the time.
_OFFSETS_RTOL = 1e-4


def centred_by_point(v: np.ndarray, w: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Values ``v`` (n,) less the ``w``-weighted (n,) mean of the values of their point (``point``
    (n,) int >= 0): what is left of them after each point's best offset."""
    total = np.maximum(np.bincount(point, weights=w), 1e-12)
    return v - (np.bincount(point, weights=w * v, minlength=len(total)) / total)[point]


class _PointOffsets:
    """The free per-point offsets of :func:`fit_fields`, eliminated in closed form: the data term
    becomes that of the residuals less each point's weighted mean (``P``: that mean), so the normal
    matrix of the fields is ``A^T W (I - P) A + regular``. It is applied, not formed (``P`` couples
    every frame that sees a point); the preconditioner is its exact frame blocks plus a coarse
    correction of one constant per frame (the slowest modes: a frame's scale against its
    neighbours', determined only through the tracks they share)."""

    def __init__(self, point: np.ndarray, frame: np.ndarray, T: int, G: int):
        self.point = np.unique(point, return_inverse=True)[1]
        self.frame, self.T, self.G = frame, T, G
        self.P = int(self.point.max()) + 1

    def total(self, w: np.ndarray) -> np.ndarray:
        """(P,) each point's total weight."""
        return np.maximum(np.bincount(self.point, weights=w, minlength=self.P), 1e-12)

    def centre(self, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The values ``v`` (n,) less the ``w``-weighted mean of their point's values."""
        return centred_by_point(v, w, self.point)

    def normal_operator(self, A, Aw, w, regular) -> scipy.sparse.linalg.LinearOperator:
        def matvec(x):
            return Aw @ self.centre(A @ x, w) + regular @ x

        return scipy.sparse.linalg.LinearOperator(regular.shape, matvec=matvec, dtype=np.float64)

    def preconditioner(self, A, w, regular):
        """``v -> (B^-1 + Z C^-1 Z^T) v``: ``B`` the frame blocks, ``A^T diag(w - w^2 / W_point) A``
        plus theirs of ``regular``; ``Z`` (T G, T) the constant field of each frame and ``C = Z^T M Z``."""
        T, G = self.T, self.G
        fine = _frame_blocks_inverse((A.T.multiply(w - w**2 / self.total(w)[self.point]).tocsr() @ A + regular).tocsr(), G)
        Z = scipy.sparse.csr_matrix((np.ones(T * G), (np.arange(T * G), np.arange(T * G) // G)), shape=(T * G, T))
        # A Z is each sample's frame indicator (bilinear weights sum to 1)
        C = scipy.sparse.csr_matrix((w, (self.point, self.frame)), shape=(self.P, T))
        coarse = np.diag(np.bincount(self.frame, weights=w, minlength=T)) + (Z.T @ regular @ Z).toarray()
        coarse -= (C.T @ scipy.sparse.diags(1 / self.total(w)) @ C).toarray()
        coarse_inverse = np.linalg.inv(coarse)
        return lambda v: fine(v) + Z @ (coarse_inverse @ (Z.T @ v))


def _frame_blocks_inverse(M: scipy.sparse.csr_matrix, G: int):
    """``v -> B^-1 v`` for the per-frame diagonal blocks ``B`` (G x G each) of the normal matrix
    ``M`` of :func:`fit_fields`, by one sparse LU of the block-diagonal matrix (a frame's nodes
    form a 2D lattice: little fill-in; the dense inverses of 50 blocks of 11 x 16 nodes took
    0.65 s per fit)."""
    coo = M.tocoo()
    own = coo.row // G == coo.col // G
    blocks = scipy.sparse.csc_matrix((coo.data[own], (coo.row[own], coo.col[own])), shape=M.shape)
    return scipy.sparse.linalg.splu(blocks).solve


def _solve_frames(M, b: np.ndarray, inverse, x0: np.ndarray, *, rtol: float) -> np.ndarray:
    """``M^-1 b`` for the SPD normal matrix of :func:`fit_fields` (a matrix or an operator) by
    conjugate gradients from ``x0``, preconditioned by the frames' diagonal blocks
    (``inverse``, of the first reweighting): frames couple only through the weak temporal term
    (and the points' offsets), so a few iterations suffice (SuperLU of the whole matrix took
    0.15 s per solve for 50 frames of 11 x 16 nodes: its fill-in on the node lattice is that of a
    3D grid)."""
    op = scipy.sparse.linalg.LinearOperator(M.shape, matvec=inverse, dtype=np.float64)
    x, _ = scipy.sparse.linalg.cg(M, b, x0=x0, M=op, rtol=rtol, maxiter=200)
    return x


def interpolation_matrix(n: int, nodes: int) -> np.ndarray:
    """(n, nodes) linear interpolation weights of pixel coordinates 0..n-1 between ``nodes``
    evenly spaced nodes (first at 0, last at n-1); rows sum to 1 (the rule of
    :func:`bilinear_weights` along one axis; stage 5's correction grid uses it too)."""
    if nodes == 1:
        return np.ones((n, 1))
    x = np.arange(n) * (nodes - 1) / max(n - 1, 1)
    i0 = np.clip(np.floor(x).astype(int), 0, nodes - 2)
    w = x - i0
    A = np.zeros((n, nodes))
    A[np.arange(n), i0] = 1 - w
    A[np.arange(n), i0 + 1] = w
    return A


def dense_fields(fields: np.ndarray, H: int, W: int) -> np.ndarray:
    """(T, gh, gw) node values -> (T, H, W) float32 bilinear fields over every pixel."""
    Wy, Wx = interpolation_matrix(H, fields.shape[1]), interpolation_matrix(W, fields.shape[2])
    return np.einsum("hi,tij,wj->thw", Wy, fields, Wx, optimize=True).astype(np.float32)


def field_values(fields: np.ndarray, samples, H: int, W: int) -> list[np.ndarray]:
    """The fields (T, gh, gw) at the pixels of per-frame samples ``(uv (n_t, 2), ...)``: (n_t,) each."""
    out = []
    for t, sample in enumerate(samples):
        nodes, w = bilinear_weights(sample[0], H, W, fields.shape[1:])
        out.append((fields[t].ravel()[nodes] * w).sum(1))
    return out


def _split(samples, keep) -> list[tuple[np.ndarray, ...]]:
    """The samples whose fold mask ``keep`` (per frame, (n_t,) bool) is set."""
    return [tuple(part[k] for part in sample) for sample, k in zip(samples, keep)]


def select_fields(samples, folds, H: int, W: int, grid: tuple[int, int], *, smoothness: tuple[float, ...], temporal: float,
                  loss_scale: float | None, point_offsets: bool = False) -> tuple[np.ndarray, float | None]:
    """Fields fitted with the smoothness weight that predicts held-out samples best, or none.

    Two-fold cross-validation over ``folds`` (per frame, (n_t,) int 0/1: e.g. the parity of the
    sample's track, so the error a point carries into every frame stays in one fold): each
    candidate of ``smoothness`` is fitted on one fold and scored on the other (weighted squared
    error, clipped at ``(3 loss_scale)^2``; with ``point_offsets`` (see :func:`fit_fields`)
    after each held-out point's best offset), and so is the zero field (the prior as it is);
    the fit then takes the next smoother candidate than the best. This is how strongly the
    data, not a fixed weight, say the prior is wrong. The same held-out errors decide each
    frame: a frame where the zero field predicts its held-out samples better than the chosen
    candidate keeps the prior (zero field there). Returns ``(fields (T, gh, gw), the smoothness
    used, or None for the zero field)``.
    """
    T = len(samples)
    clip = (3 * loss_scale) ** 2 if loss_scale else np.inf

    def frame_errors(fields, held):
        """(T,) weighted clipped squared errors of each frame's held-out samples."""
        base = [sample[2] if len(sample) > 2 else np.ones(len(sample[1])) for sample in held]
        r = np.concatenate([p - sample[1] for p, sample in zip(field_values(fields, held, H, W), held)])
        if point_offsets and len(r):
            r = centred_by_point(r, np.concatenate(base), np.unique(np.concatenate([sample[3] for sample in held]),
                                                                     return_inverse=True)[1])
        frame = np.concatenate([np.full(len(b), t) for t, b in enumerate(base)])
        return np.bincount(frame, weights=np.concatenate(base) * np.minimum(r ** 2, clip), minlength=T)

    def fit(part, lam):
        return fit_fields(part, H, W, grid, smoothness=lam, temporal=temporal, loss_scale=loss_scale, point_offsets=point_offsets)

    halves = [_split(samples, [f == k for f in folds]) for k in (0, 1)]
    zero = np.zeros((T, *grid))
    errors = {None: sum(frame_errors(zero, halves[1 - k]) for k in (0, 1))}
    for lam in smoothness:
        errors[lam] = sum(frame_errors(fit(halves[k], lam), halves[1 - k]) for k in (0, 1))
    best = min(errors, key=lambda lam: (errors[lam].sum(), lam is not None))
    if best is None:
        return zero, None
    # one candidate smoother than the optimum: the held-out points share the reconstruction's
    # smooth systematic errors (focal length, cameras), so cross-validation under-smooths
    ordered = sorted(smoothness)
    best = ordered[min(ordered.index(best) + 1, len(ordered) - 1)]
    fields = fit(samples, best)
    fields[errors[best] > errors[None]] = 0
    return fields, best
