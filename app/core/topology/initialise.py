"""Starting positions for topology discovery that avoid mirror solutions.

Two routes, chosen from the data:

* anchors first (anchor-to-anchor ranges connect every anchor to at least 3 others):
  classical MDS of the shortest-path-completed anchor distances, refined by weighted SMACOF
  with Huber reweighting (NLOS ranges), in 2-D (ceiling mounts; 3-D MDS of such sites fails),
  then every tag stop by multilateration on the side of the anchors' plane away from the
  ceiling;
* joint (anchor-to-tag ranges only): the missing distances are completed with the
  triangle-inequality lower bound (shortest paths overestimate tag-to-tag distances under a
  ceiling by metres), classical MDS in 3-D and weighted SMACOF with weight 0 for the
  completed pairs; the tags are then re-placed by multilateration below the anchors.

The result is relative: anchors' best-fit plane at z = 0, tags below it (z < 0).
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, shortest_path

from app.core.topology import geometry as geo
from app.errors import CalibrationError

log = logging.getLogger(__name__)

#: Largest number of devices for the dense joint route.
MAX_JOINT_DEVICES = 1500


def _dense(n: int, i: np.ndarray, j: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dm = np.zeros((n, n))
    known = np.zeros((n, n), dtype=bool)
    dm[i, j] = dm[j, i] = d
    known[i, j] = known[j, i] = True
    return dm, known


def _complete_paths(dm: np.ndarray, known: np.ndarray) -> np.ndarray:
    graph = sp.csr_matrix(np.where(known, dm, 0.0))
    sp_d = shortest_path(graph, directed=False)
    out = np.where(known, dm, sp_d)
    np.fill_diagonal(out, 0.0)
    return out


def _anchors_first_ok(n: int, i: np.ndarray, j: np.ndarray, is_tag: np.ndarray) -> bool:
    anchors = np.flatnonzero(~is_tag)
    if anchors.size < 4:
        return False
    aa = ~is_tag[i] & ~is_tag[j]
    deg = np.bincount(np.r_[i[aa], j[aa]], minlength=n)[anchors]
    if deg.min() < 3:
        return False
    pos = np.full(n, -1)
    pos[anchors] = np.arange(anchors.size)
    g = sp.coo_matrix((np.ones(int(aa.sum())), (pos[i[aa]], pos[j[aa]])),
                      shape=(anchors.size, anchors.size))
    return connected_components(g, directed=False)[0] == 1


def _embed_anchors(dm: np.ndarray, known: np.ndarray, complete: np.ndarray) -> np.ndarray:
    """2-D layout of the anchors (z = 0): ceiling and wall mounts are nearly coplanar, and
    a 3-D embedding turns noise, NLOS ranges and path completion into fake heights; the
    heights come from the least squares with the tags."""
    x, _ = geo.classical_mds(complete, 2)
    x = geo.robust_smacof(dm, known.astype(float), x)
    return np.column_stack([x, np.zeros(x.shape[0])])


def _place_tags(x: np.ndarray, located: np.ndarray, i: np.ndarray, j: np.ndarray,
                d: np.ndarray, todo: np.ndarray) -> np.ndarray:
    """Multilaterate the devices ``todo`` from located partners, below the located ones."""
    x = x.copy()
    anchors = np.flatnonzero(located)
    plane = geo.fit_plane(x[anchors]) if anchors.size >= 3 else None
    down = -plane.normal if plane is not None else np.array([0.0, 0.0, -1.0])
    partners: list[list[tuple[int, float]]] = [[] for _ in range(x.shape[0])]
    for a, b, r in zip(i, j, d):
        if located[a] and not located[b]:
            partners[b].append((a, r))
        elif located[b] and not located[a]:
            partners[a].append((b, r))
    ok = [t for t in todo if len(partners[t]) >= 3]
    if not ok:
        return x
    width = max(len(partners[t]) for t in ok)
    pa = np.zeros((len(ok), width, 3))
    pr = np.zeros((len(ok), width))
    pv = np.zeros((len(ok), width), dtype=bool)
    for row, t in enumerate(ok):
        for col, (a, r) in enumerate(partners[t]):
            pa[row, col], pr[row, col], pv[row, col] = x[a], r, True
    x[ok] = geo.multilaterate(pa, pr, pv, down=down)
    return x


def relative_positions(n: int, pair_i: np.ndarray, pair_j: np.ndarray, dist_m: np.ndarray,
                       is_tag: np.ndarray) -> np.ndarray:
    """Starting positions (n, 3) [m] in a relative frame from pair distances.

    ``pair_i``, ``pair_j`` (P,) device indices, ``dist_m`` (P,) a robust distance per pair
    (median of its rows), ``is_tag`` (n,). Anchors' plane is z = 0, tags below.
    Raises CalibrationError when the joint route is needed but the site is too large.
    """
    i, j, d = np.asarray(pair_i), np.asarray(pair_j), np.asarray(dist_m, dtype=float)
    tags = np.asarray(is_tag, dtype=bool)
    if _anchors_first_ok(n, i, j, tags):
        anchors = np.flatnonzero(~tags)
        pos = np.full(n, -1)
        pos[anchors] = np.arange(anchors.size)
        aa = ~tags[i] & ~tags[j]
        dm, known = _dense(anchors.size, pos[i[aa]], pos[j[aa]], d[aa])
        xa = _embed_anchors(dm, known, _complete_paths(dm, known))
        x = np.zeros((n, 3))
        x[anchors] = xa
        located = ~tags
        route = "anchors first"
    else:
        if n > MAX_JOINT_DEVICES:
            raise CalibrationError(
                f"{n} devices without enough anchor-to-anchor ranges: record anchor-to-anchor "
                "ranges (every anchor to at least 3 others) for a site of this size")
        dm, known = _dense(n, i, j, d)
        comp = geo.complete_lower_bound(dm, known)
        if np.isnan(comp).any():
            comp = np.where(np.isnan(comp), _complete_paths(dm, known), comp)
        x, _ = geo.classical_mds(comp, 3)
        x = geo.robust_smacof(dm, known.astype(float), x)
        located = ~tags
        route = "joint"
    x = _orient(x, tags)
    # tags (and anything left) below the anchors' plane
    x = _place_tags(x, located, i, j, d, np.flatnonzero(~located))
    x = _orient(x, tags)
    log.debug("initialisation route: %s", route)
    return x


def _orient(x: np.ndarray, tags: np.ndarray) -> np.ndarray:
    """Rotate so the anchors' plane is z = 0 with tags (mostly) below it."""
    anchors = np.flatnonzero(~tags)
    if anchors.size < 3:
        return x
    plane = geo.fit_plane(x[anchors])
    nrm = plane.normal
    helper = np.eye(3)[int(np.argmin(np.abs(nrm)))]
    e1 = np.cross(helper, nrm)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(nrm, e1)
    rot = np.vstack([e1, e2, nrm])
    y = (x - plane.centroid) @ rot.T
    if tags.any() and np.median(y[tags, 2]) > 0:
        y[:, 2] = -y[:, 2]
    return y
