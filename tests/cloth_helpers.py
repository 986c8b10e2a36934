"""Small meshes and brute-force geometric checks shared by the cloth tests."""

import numpy as np


def grid(n, size, origin=(0.0, 0.0), y=0.0):
    """n x n vertex sheet of edge `size` [m] in the XZ plane at height y, alternating diagonals."""
    s = np.linspace(0.0, size, n)
    X, Z = np.meshgrid(s, s, indexing="ij")
    v = np.stack([X.ravel() + origin[0], np.full(X.size, y), Z.ravel() + origin[1]], 1).astype(np.float32)
    t = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            b, c, d = a + 1, a + n, a + n + 1
            t += [(a, b, d), (a, d, c)] if (i + j) % 2 == 0 else [(a, b, c), (b, d, c)]
    return v, np.asarray(t, np.int32)


def edge_triangle_intersections(x, edges, tri):
    """Number of (edge, triangle) pairs without a shared node where the segment crosses the
    triangle (float64 brute force over all pairs)."""
    x = np.asarray(x, np.float64)
    p, q = x[edges[:, 0]][:, None], x[edges[:, 1]][:, None]
    a, b, c = x[tri[:, 0]][None], x[tri[:, 1]][None], x[tri[:, 2]][None]
    n = np.cross(b - a, c - a)
    dp = ((p - a) * n).sum(-1)
    dq = ((q - a) * n).sum(-1)
    cand = dp * dq < 0
    for k in range(3):
        for j in range(2):
            cand &= edges[:, j][:, None] != tri[:, k][None]
    tt = dp / np.where(cand, dp - dq, 1.0)
    r = p + tt[..., None] * (q - p)
    s1 = (np.cross(b - a, r - a) * n).sum(-1)
    s2 = (np.cross(c - b, r - b) * n).sum(-1)
    s3 = (np.cross(a - c, r - c) * n).sum(-1)
    inside = ((s1 > 0) & (s2 > 0) & (s3 > 0)) | ((s1 < 0) & (s2 < 0) & (s3 < 0))
    return int((cand & inside).sum())


def convex_inside(points, verts, tris):
    """Boolean per point: strictly inside the closed convex triangle mesh (outward faces)."""
    v = np.asarray(verts, np.float64)
    fn = np.cross(v[tris[:, 1]] - v[tris[:, 0]], v[tris[:, 2]] - v[tris[:, 0]])
    fn /= np.linalg.norm(fn, axis=1)[:, None]
    off = (fn * v[tris[:, 0]]).sum(1)
    return ((np.asarray(points, np.float64) @ fn.T - off[None]) < 0.0).all(1)
