"""Labels over a mesh by graph cuts: alpha-expansion on a Potts model (issue 34).

The energy of a labelling ``l`` of the faces is

    E(l) = sum_i U[i, l_i] + sum_(i,j) w_ij [l_i != l_j]

with ``U`` the per-face costs (the caller's: minus log-probabilities and geometric
evidence, times the face's area) and ``w_ij`` the price of a label border between two
faces that share an edge. Alpha-expansion (Boykov, Veksler & Zabih, "Fast approximate
energy minimization via graph cuts", PAMI 2001) visits each label ``a`` in turn and lets
every face either keep its label or take ``a``, whichever the minimum cut of a two-terminal
graph says is cheaper overall; for a Potts border price every such move is exactly
solvable (Kolmogorov & Zabih, PAMI 2004: the pair terms are submodular), and the result is
within a factor 2 of the global minimum. The cuts are PyMaxflow's (Boykov-Kolmogorov).
"""

import maxflow
import numpy as np


def energy(unary: np.ndarray, pairs: np.ndarray, weights: np.ndarray, labels: np.ndarray) -> float:
    """E(labels) for costs ``unary`` [F, L], face ``pairs`` [E, 2] and border prices ``weights`` [E]."""
    data = float(unary[np.arange(len(labels)), labels].sum())
    return data + float(weights[labels[pairs[:, 0]] != labels[pairs[:, 1]]].sum())


def expand(unary: np.ndarray, pairs: np.ndarray, weights: np.ndarray, labels: np.ndarray, alpha: int) -> np.ndarray:
    """The best labelling one alpha-expansion move away from ``labels``.

    Node i in the sink set (segment 1) takes ``alpha``; the source set keeps its label.
    A pair's costs over (keep, take) are A = w[l_i != l_j], B = w[l_i != a] (i keeps, j
    takes), C = w[a != l_j] (i takes), D = 0, written as A + (C - A) x_i + (D - C) x_j +
    (B + C - A - D)(1 - x_i) x_j: the last term is an edge i -> j, the rest unary.
    """
    n = len(labels)
    take = unary[:, alpha].astype(np.float64).copy()  # cost when x_i = 1 (sink side: source edge cut)
    keep = unary[np.arange(n), labels].astype(np.float64).copy()  # cost when x_i = 0
    i, j = pairs[:, 0], pairs[:, 1]
    li, lj = labels[i], labels[j]
    a = weights * (li != lj)
    b = weights * (li != alpha)
    c = weights * (lj != alpha)
    _linear(take, keep, i, c - a)
    _linear(take, keep, j, -c)
    between = b + c - a
    graph = maxflow.Graph[float](n, len(pairs))
    nodes = graph.add_nodes(n)
    shift = np.minimum(take, keep)  # constants do not change the cut; non-negative capacities
    graph.add_grid_tedges(nodes, take - shift, keep - shift)
    useful = between > 0
    if useful.any():
        graph.add_edges(i[useful], j[useful], between[useful], np.zeros(int(useful.sum())))
    graph.maxflow()
    moved = graph.get_grid_segments(nodes)  # True: sink side, takes alpha
    out = labels.copy()
    out[moved] = alpha
    return out


def _linear(take: np.ndarray, keep: np.ndarray, node: np.ndarray, coefficient: np.ndarray) -> None:
    """Add ``coefficient * x_node``: to the take cost when positive, minus it to the keep cost when not."""
    np.add.at(take, node, np.maximum(coefficient, 0.0))
    np.add.at(keep, node, np.maximum(-coefficient, 0.0))


def alpha_expansion(
    unary: np.ndarray,
    pairs: np.ndarray,
    weights: np.ndarray,
    *,
    labels: np.ndarray | None = None,
    candidates: np.ndarray | None = None,
    max_cycles: int = 5,
    progress=None,
) -> np.ndarray:
    """A low-energy labelling [F] (int64) of costs ``unary`` [F, L]: cycles of expansion moves
    over ``candidates`` (default: every label that is some face's cheapest or second
    cheapest) until a cycle lowers the energy by less than 1e-6 of it, or ``max_cycles``.
    Starts from ``labels`` (default: each face's cheapest). ``progress(done, total)`` is called
    before each move (a cancellation point)."""
    n, count = unary.shape
    if n == 0:
        return np.zeros(0, np.int64)
    current = np.asarray(unary.argmin(1) if labels is None else labels, np.int64)
    if candidates is None:
        cheapest = np.argsort(unary, axis=1)[:, :2]
        candidates = np.unique(cheapest)
    best = energy(unary, pairs, weights, current)
    for cycle in range(max_cycles):
        before = best
        for k, alpha in enumerate(candidates):
            if progress is not None:
                progress(cycle * len(candidates) + k, max_cycles * len(candidates))
            proposal = expand(unary, pairs, weights, current, int(alpha))
            value = energy(unary, pairs, weights, proposal)
            if value < best:
                current, best = proposal, value
        if before - best <= 1e-6 * max(abs(before), 1.0):
            break
    return current
