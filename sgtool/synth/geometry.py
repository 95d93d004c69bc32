"""Triangle-mesh primitives for the synthetic room: subdivided boxes and cylinders.

Every primitive carries its own vertices (no sharing between primitives), one class id per
triangle, and per-vertex normals pointing to the side the camera sees (outwards for objects,
inwards for the room shell).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# (u, v) axes per face axis a, so that e_u x e_v = e_a
_UV = {0: (1, 2), 1: (2, 0), 2: (0, 1)}


@dataclass
class MeshBuilder:
    """Accumulates triangles with per-triangle class ids."""

    cell_m: float = 0.2  # target grid spacing of subdivided faces (for dense vertex colours)
    vertices: list[np.ndarray] = field(default_factory=list)
    normals: list[np.ndarray] = field(default_factory=list)
    triangles: list[np.ndarray] = field(default_factory=list)
    labels: list[np.ndarray] = field(default_factory=list)
    n_vertices: int = 0

    def _add(self, v: np.ndarray, n: np.ndarray, tri: np.ndarray, label: int) -> None:
        self.vertices.append(v.astype(np.float64))
        self.normals.append(n.astype(np.float64))
        self.triangles.append(tri.astype(np.int64) + self.n_vertices)
        self.labels.append(np.full(len(tri), label, dtype=np.int64))
        self.n_vertices += len(v)

    def face(self, axis: int, sign: int, coord: float, lo: np.ndarray, hi: np.ndarray, label: int):
        """An axis-aligned rectangle at ``x[axis] = coord`` facing ``sign`` (+1/-1)."""
        ua, va = _UV[axis]
        nu = max(1, int(np.ceil((hi[ua] - lo[ua]) / self.cell_m)))
        nv = max(1, int(np.ceil((hi[va] - lo[va]) / self.cell_m)))
        us = np.linspace(lo[ua], hi[ua], nu + 1)
        vs = np.linspace(lo[va], hi[va], nv + 1)
        uu, vv = np.meshgrid(us, vs, indexing="ij")  # [nu+1, nv+1]
        v = np.zeros((uu.size, 3))
        v[:, axis] = coord
        v[:, ua] = uu.ravel()
        v[:, va] = vv.ravel()
        idx = np.arange(uu.size).reshape(nu + 1, nv + 1)
        a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
        c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
        tri = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
        if sign < 0:
            tri = tri[:, ::-1]
        n = np.zeros((len(v), 3))
        n[:, axis] = sign
        self._add(v, n, tri, label)

    def box(self, lo, hi, label: int, inward: bool = False, skip: tuple[str, ...] = ()) -> None:
        """Axis-aligned box [lo, hi]; ``inward`` for the room shell; ``skip`` e.g. ("z-",)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        for axis in range(3):
            for sign, coord in ((-1, lo[axis]), (1, hi[axis])):
                if f"{'xyz'[axis]}{'-' if sign < 0 else '+'}" in skip:
                    continue
                self.face(axis, -sign if inward else sign, coord, lo, hi, label)

    def cylinder(
        self, cx: float, cy: float, z0: float, z1: float, r: float, label: int, segments: int = 24
    ) -> None:
        """Vertical closed cylinder of radius ``r`` from ``z0`` to ``z1``."""
        ang = np.arange(segments) * (2 * np.pi / segments)
        ring = np.stack([cx + r * np.cos(ang), cy + r * np.sin(ang)], 1)
        nz = max(1, int(np.ceil((z1 - z0) / self.cell_m)))
        zs = np.linspace(z0, z1, nz + 1)
        # side: (segments + 1) columns so the seam has its own vertices
        ring_c = np.concatenate([ring, ring[:1]])
        rad = np.concatenate([np.stack([np.cos(ang), np.sin(ang)], 1)] * 1 + [[[1.0, 0.0]]])
        v = np.concatenate([np.column_stack([ring_c, np.full(segments + 1, z)]) for z in zs])
        n = np.tile(np.column_stack([rad, np.zeros(segments + 1)]), (nz + 1, 1))
        idx = np.arange(len(v)).reshape(nz + 1, segments + 1)
        a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
        c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
        tri = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
        self._add(v, n, tri, label)
        for z, s in ((z0, -1), (z1, 1)):
            v = np.concatenate([[[cx, cy, z]], np.column_stack([ring, np.full(segments, z)])])
            n = np.tile([0.0, 0.0, float(s)], (len(v), 1))
            i = np.arange(segments) + 1
            tri = np.stack([np.zeros(segments, int), i, np.roll(i, -1)], 1)
            if s < 0:
                tri = tri[:, ::-1]
            self._add(v, n, tri, label)

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """-> vertices [V, 3] f64, normals [V, 3] f64, triangles [T, 3] i64, labels [T] i64."""
        return (
            np.concatenate(self.vertices),
            np.concatenate(self.normals),
            np.concatenate(self.triangles),
            np.concatenate(self.labels),
        )
