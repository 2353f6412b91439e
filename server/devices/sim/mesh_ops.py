"""Mesh geometry for tissue changes: a triangle mesh whose vertices carry material
coordinates (``MeshState``), cut by a plane and closed, its volume, its lumped vertex areas,
and the weighted rigid fit of its positions onto its material (``server.devices.sim.changes``
builds on these).

Lengths in mm.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt
import open3d as o3d

from server.geometry.transforms import FloatArray, apply_T, make_T

IntArray = npt.NDArray[np.int64]


@dataclasses.dataclass
class MeshState:
    """A triangle mesh whose vertices carry material coordinates; the operations below change
    it in place."""

    V: FloatArray  # current positions (reference mesh frame)
    M: FloatArray  # material coordinates
    F: IntArray


def clip_state(s: MeshState, d: FloatArray) -> None:
    """Keep the part of the mesh where ``d`` (per vertex, linear in space) is ≤ 0, split the
    triangles the plane crosses, and close each cut loop with a fan from its centroid (exact
    for convex sections, as every part of the procedural samples has). Edge and cap points
    get interpolated material coordinates."""
    d = np.where(d == 0.0, -1e-12, d)  # a vertex on the plane stays: no zero-length edges
    out = d > 0.0
    n_out = out[s.F].sum(axis=1)
    faces = [s.F[n_out == 0]]
    V, M = [s.V], [s.M]
    n_vertex = len(s.V)
    edge_index: dict[tuple[int, int], int] = {}

    def point(u: int, v: int) -> int:
        nonlocal n_vertex
        key = (min(u, v), max(u, v))
        if key not in edge_index:
            t = d[u] / (d[u] - d[v])
            V.append((s.V[u] + t * (s.V[v] - s.V[u]))[None])
            M.append((s.M[u] + t * (s.M[v] - s.M[u]))[None])
            edge_index[key] = n_vertex
            n_vertex += 1
        return edge_index[key]

    boundary: list[tuple[int, int]] = []  # directed edges on the plane, as the kept faces run
    new_faces = []
    split = (n_out == 1) | (n_out == 2)
    for tri, k in zip(s.F[split], n_out[split], strict=True):
        flags = out[tri] if k == 1 else ~out[tri]
        r = int(np.argmax(flags))  # the odd vertex first, keeping the winding
        a, b, c = (int(x) for x in np.roll(tri, -r))
        pab, pac = point(a, b), point(a, c)
        if k == 1:  # a is out: the quad b, c, pac, pab stays
            new_faces += [(pab, b, c), (pab, c, pac)]
            boundary.append((pac, pab))
        else:  # only a stays
            new_faces.append((a, pab, pac))
            boundary.append((pab, pac))
    Vn, Mn = np.concatenate(V), np.concatenate(M)
    cap: list[tuple[FloatArray, FloatArray]] = []  # each loop's centre: (V, M)
    for loop in _loops(boundary):
        centre = len(Vn) + len(cap)
        members = sorted({u for u, _ in loop})
        cap.append((Vn[members].mean(axis=0), Mn[members].mean(axis=0)))
        new_faces += [(centre, v, u) for u, v in loop]
    if cap:
        Vn = np.vstack([Vn, [p for p, _ in cap]])
        Mn = np.vstack([Mn, [m for _, m in cap]])
    F = np.vstack([*faces, np.asarray(new_faces, dtype=np.int64).reshape(-1, 3)])
    s.V, s.M, s.F = Vn, Mn, F
    keep_faces(s, np.ones(len(F), dtype=bool))


def _loops(edges: list[tuple[int, int]]) -> list[list[tuple[int, int]]]:
    """Closed loops of directed edges (open chains, from an open mesh, are left uncapped)."""
    nxt: dict[int, list[int]] = {}
    for u, v in edges:
        nxt.setdefault(u, []).append(v)
    loops = []
    for start in list(nxt):
        while nxt.get(start):
            loop, u = [], start
            while nxt.get(u):
                v = nxt[u].pop()
                loop.append((u, v))
                u = v
                if u == start:
                    break
            if u == start and len(loop) >= 3:
                loops.append(loop)
    return loops


def keep_faces(s: MeshState, keep: npt.NDArray[np.bool_]) -> None:
    F = s.F[keep]
    used = np.unique(F)
    remap = np.full(len(s.V), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    s.V, s.M, s.F = s.V[used], s.M[used], remap[F]


def volume(V: FloatArray, F: IntArray) -> float:
    """Enclosed volume (mm³; the parts' overlaps counted as often as they overlap)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def kept_volume(V: FloatArray, F: IntArray, d: FloatArray, p: FloatArray) -> float:
    """Volume of the closed part where d ≤ 0, without building it: with the apex on the cut
    plane its cap adds nothing, so only the kept (and split) faces count."""
    X = V - p
    out = d > 0.0
    n_out = out[F].sum(axis=1)
    total = volume(X, F[n_out == 0])
    for k in (1, 2):
        T = F[n_out == k]
        if len(T) == 0:
            continue
        flags = out[T] if k == 1 else ~out[T]
        r = np.argmax(flags, axis=1)
        T = np.take_along_axis(T, (r[:, None] + np.arange(3)) % 3, axis=1)
        a, b, c = (X[T[:, j]] for j in range(3))
        da, db, dc = (d[T[:, j]][:, None] for j in range(3))
        pab, pac = a + da / (da - db) * (b - a), a + da / (da - dc) * (c - a)
        tris = [(pab, b, c), (pab, c, pac)] if k == 1 else [(a, pab, pac)]
        for x, y, z in tris:
            total += float(np.einsum("ij,ij->i", x, np.cross(y, z)).sum() / 6.0)
    return total


def weights(s: MeshState) -> FloatArray:
    """Lumped vertex areas of the material surface (mm²)."""
    a, b, c = (s.M[s.F[:, j]] for j in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    w = np.zeros(len(s.M))
    np.add.at(w, s.F.ravel(), np.repeat(area / 3.0, 3))
    return w


def centroid(s: MeshState) -> FloatArray:
    w = weights(s)
    return (w[:, None] * s.V).sum(axis=0) / w.sum()


def rigid_fit(s: MeshState, *, w: FloatArray | None = None) -> tuple[FloatArray, float]:
    """(T, rms): the weighted best rigid motion with V ≈ T · M (Kabsch), and its residual;
    weighted by the lumped vertex areas unless ``w`` is given."""
    if np.array_equal(s.V, s.M):
        return np.eye(4), 0.0
    w = weights(s) if w is None else w
    cm = (w[:, None] * s.M).sum(axis=0) / w.sum()
    cv = (w[:, None] * s.V).sum(axis=0) / w.sum()
    H = ((s.M - cm) * w[:, None]).T @ (s.V - cv)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = make_T(R, cv - R @ cm)
    residual = s.V - apply_T(T, s.M)
    return T, float(np.sqrt((w * (residual**2).sum(axis=1)).sum() / w.sum()))


def scale_change(
    s: MeshState, T_fit: FloatArray, T_mesh_sample: FloatArray
) -> tuple[float, tuple[float, float, float]]:
    w = weights(s)
    cm = (w[:, None] * s.M).sum(axis=0) / w.sum()
    cv = (w[:, None] * s.V).sum(axis=0) / w.sum()
    R_ref = T_mesh_sample[:3, :3]
    P = (s.M - cm) @ R_ref  # reference sample axes
    Q = (s.V - cv) @ (T_fit[:3, :3] @ R_ref)  # the changed sample's truth axes
    iso = np.sqrt((w * (Q**2).sum(axis=1)).sum() / (w * (P**2).sum(axis=1)).sum())
    axes = np.sqrt((w[:, None] * Q**2).sum(axis=0) / (w[:, None] * P**2).sum(axis=0))
    pct = 100.0 * (axes - 1.0)
    return float(100.0 * (iso - 1.0)), (float(pct[0]), float(pct[1]), float(pct[2]))


def vertex_normals(V: FloatArray, F: IntArray) -> FloatArray:
    a, b, c = (V[F[:, j]] for j in range(3))
    fn = np.cross(b - a, c - a)  # area-weighted, outward for the meshes' winding
    n = np.zeros_like(V)
    for j in range(3):
        np.add.at(n, F[:, j], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def components(F: IntArray, n_vertices: int) -> IntArray:
    """Connected component label per vertex (through shared triangle vertices)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rows = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    cols = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def clip_mesh(
    mesh: o3d.geometry.TriangleMesh, *, normal: npt.ArrayLike, point: npt.ArrayLike
) -> o3d.geometry.TriangleMesh:
    """A closed mesh cut by a plane: what lies on the ``normal`` side of ``point`` goes."""
    V = np.asarray(mesh.vertices, dtype=np.float64)
    s = MeshState(V=V.copy(), M=V.copy(), F=np.asarray(mesh.triangles, dtype=np.int64))
    clip_state(s, (V - np.asarray(point, dtype=np.float64)) @ np.asarray(normal, dtype=float))
    out = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(s.V), o3d.utility.Vector3iVector(s.F.astype(np.int32))
    )
    out.compute_vertex_normals()
    return out
