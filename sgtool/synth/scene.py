"""The procedural semantic room: layout, classes, textures and shading.

World frame: z up, the room spans [0, Lx] x [0, Ly] x [0, Lz] metres. Surfaces are textured
by smooth 3D colour noise (sums of seeded sinusoids of the world position, 0.5-4 cycles per
metre, so there are gradients everywhere but nothing that aliases at 160x120) plus a soft
per-class pattern, and shaded Lambertian by one point light under the ceiling plus ambient
light. Shading depends on position and normal only, never on the viewer, so every view of a
point has the same colour (brightness constancy for photometric tracking).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgtool.synth.geometry import MeshBuilder

#: class id -> (name, display colour); ids are the label values written to label PNGs.
CLASSES: list[tuple[str, tuple[int, int, int]]] = [
    ("floor", (152, 223, 138)),
    ("wall", (174, 199, 232)),
    ("ceiling", (200, 200, 200)),
    ("bed", (255, 187, 120)),
    ("sofa", (140, 86, 75)),
    ("table", (255, 152, 150)),
    ("chair", (214, 39, 40)),
    ("shelf", (148, 103, 189)),
    ("cabinet", (31, 119, 180)),
    ("lamp", (188, 189, 34)),
    ("picture", (196, 156, 148)),
    ("door", (227, 119, 194)),
    ("rug", (23, 190, 207)),
]
CLASS_ID = {name: i for i, (name, _) in enumerate(CLASSES)}
#: label PNG value meaning "no class" (never written by the renderer: the room is closed).
LABEL_IGNORE_VALUE = 255

# albedo base colours per class (linear-ish RGB in [0, 1])
_ALBEDO = {
    "floor": (0.55, 0.42, 0.30),
    "wall": (0.80, 0.78, 0.70),
    "ceiling": (0.85, 0.85, 0.85),
    "bed": (0.35, 0.45, 0.70),
    "sofa": (0.55, 0.25, 0.22),
    "table": (0.60, 0.45, 0.28),
    "chair": (0.30, 0.30, 0.32),
    "shelf": (0.70, 0.62, 0.45),
    "cabinet": (0.45, 0.55, 0.50),
    "lamp": (0.90, 0.85, 0.55),
    "picture": (0.50, 0.35, 0.60),
    "door": (0.62, 0.50, 0.38),
    "rug": (0.65, 0.25, 0.35),
}

N_WAVES = 6


@dataclass
class Room:
    """Triangle mesh of the room with per-triangle classes and texture parameters."""

    size: np.ndarray  # [3] metres (Lx, Ly, Lz)
    vertices: np.ndarray  # [V, 3] float64 metres
    normals: np.ndarray  # [V, 3] float64, towards the visible side
    triangles: np.ndarray  # [T, 3] int64
    tri_labels: np.ndarray  # [T] int64 class ids
    vertex_labels: np.ndarray  # [V] int64
    light: np.ndarray  # [3] point-light position
    wave_k: np.ndarray  # [C, N_WAVES, 3] cycles per metre along a direction
    wave_phase: np.ndarray  # [C, N_WAVES]
    wave_amp: np.ndarray  # [C, N_WAVES, 3] per-channel amplitudes
    albedo: np.ndarray  # [C, 3]
    #: [T, 3] per-triangle base albedo replacing the class albedo (``--appearance varied``)
    tri_albedo: np.ndarray | None = None

    @property
    def class_names(self) -> list[str]:
        return [n for n, _ in CLASSES]

    def colors(
        self,
        points: np.ndarray,
        normals: np.ndarray,
        labels: np.ndarray,
        base: np.ndarray | None = None,
    ) -> np.ndarray:
        """Shaded colour of surface points.

        Args:
            points: [N, 3] world metres. normals: [N, 3] unit, towards the viewer.
            labels: [N] class ids.
            base: [N, 3] base albedo per point instead of the class albedo (the per-class
                texture still modulates it).

        Returns:
            rgb: [N, 3] float32 in [0, 1].
        """
        points = np.asarray(points, dtype=np.float32)
        normals = np.asarray(normals, dtype=np.float32)
        albedo = np.empty((len(points), 3), dtype=np.float32)
        # einsum (not @): no multithreaded BLAS on these thin matrices
        for c in np.unique(labels):
            m = labels == c
            k = (2 * np.pi * self.wave_k[c]).astype(np.float32)  # [W, 3]
            arg = np.einsum("nc,wc->nw", points[m], k) + self.wave_phase[c].astype(np.float32)
            tex = np.einsum("nw,wc->nc", np.sin(arg), self.wave_amp[c].astype(np.float32))
            ref = self.albedo[c].astype(np.float32) if base is None else base[m].astype(np.float32)
            albedo[m] = ref * (1.0 + tex)
        to_light = self.light.astype(np.float32)[None, :] - points
        dist2 = np.einsum("nc,nc->n", to_light, to_light)
        lam = np.clip(np.einsum("nc,nc->n", normals, to_light) / np.sqrt(dist2 + 1e-12), 0, 1)
        shade = 0.35 + 0.9 * lam / (1.0 + 0.06 * dist2)
        return np.clip(albedo * shade[:, None], 0.0, 1.0).astype(np.float32)

    def vertex_colors(self) -> np.ndarray:
        """[V, 3] float32 shaded colour of every vertex (what a camera sees there)."""
        base = None
        if self.tri_albedo is not None:
            base = np.zeros((len(self.vertices), 3))
            base[self.triangles.ravel()] = np.repeat(self.tri_albedo, 3, axis=0)
        return self.colors(self.vertices, self.normals, self.vertex_labels, base)


def build_room(seed: int = 0) -> Room:
    """The seeded room: size, furniture positions and textures vary slightly with ``seed``."""
    rng = np.random.default_rng([seed, 11])
    lx, ly, lz = 6.0 + rng.uniform(-0.3, 0.3), 5.0 + rng.uniform(-0.3, 0.3), 2.8
    jit = lambda: rng.uniform(-0.1, 0.1)  # noqa: E731
    b = MeshBuilder(cell_m=0.1)
    c = CLASS_ID
    # shell: floor, ceiling, four walls
    b.face(2, 1, 0.0, np.array([0, 0, 0]), np.array([lx, ly, lz]), c["floor"])
    b.face(2, -1, lz, np.array([0, 0, 0]), np.array([lx, ly, lz]), c["ceiling"])
    b.face(0, 1, 0.0, np.array([0, 0, 0]), np.array([lx, ly, lz]), c["wall"])
    b.face(0, -1, lx, np.array([0, 0, 0]), np.array([lx, ly, lz]), c["wall"])
    b.face(1, 1, 0.0, np.array([0, 0, 0]), np.array([lx, ly, lz]), c["wall"])
    b.face(1, -1, ly, np.array([0, 0, 0]), np.array([lx, ly, lz]), c["wall"])
    # bed against the north wall (y = ly)
    x0 = 0.4 + jit()
    b.box([x0, ly - 2.1, 0], [x0 + 1.6, ly - 0.1, 0.35], c["bed"], skip=("z-",))
    b.box([x0 + 0.05, ly - 2.05, 0.35], [x0 + 1.55, ly - 0.15, 0.55], c["bed"], skip=("z-",))
    b.box([x0, ly - 0.1, 0], [x0 + 1.6, ly, 1.1], c["bed"], skip=("z-", "y+"))
    # sofa against the west wall (x = 0)
    y0 = 0.6 + jit()
    b.box([0.1, y0, 0], [1.0, y0 + 2.0, 0.45], c["sofa"], skip=("z-",))
    b.box([0.1, y0, 0.45], [0.3, y0 + 2.0, 0.9], c["sofa"], skip=("z-",))
    b.box([0.3, y0, 0.45], [1.0, y0 + 0.2, 0.65], c["sofa"], skip=("z-",))
    b.box([0.3, y0 + 1.8, 0.45], [1.0, y0 + 2.0, 0.65], c["sofa"], skip=("z-",))
    # pictures: above the sofa, above the bed, on the east wall, above the shelf's right
    b.box([0.0, y0 + 0.5, 1.3], [0.03, y0 + 1.5, 1.9], c["picture"], skip=("x-",))
    b.box([x0 + 0.3, ly - 0.03, 1.35], [x0 + 1.3, ly, 1.95], c["picture"], skip=("y+",))
    py = ly / 2 + 0.2 + jit()
    b.box([lx - 0.03, py, 1.2], [lx, py + 0.8, 1.8], c["picture"], skip=("x+",))
    b.box([lx - 0.03, py - 1.6, 1.1], [lx, py - 1.1, 1.5], c["picture"], skip=("x+",))
    b.box([lx - 2.4, ly - 0.03, 1.0], [lx - 1.5, ly, 1.7], c["picture"], skip=("y+",))
    # table with four legs near the east wall (x = lx)
    tx, ty = lx - 1.6 + jit(), 1.5 + jit()
    b.box([tx, ty, 0.72], [tx + 1.0, ty + 1.2, 0.76], c["table"])
    for dx, dy in ((0.05, 0.05), (0.9, 0.05), (0.05, 1.1), (0.9, 1.1)):
        b.box(
            [tx + dx, ty + dy, 0],
            [tx + dx + 0.05, ty + dy + 0.05, 0.72],
            c["table"],
            skip=("z-", "z+"),
        )
    # two chairs at the table
    for cx0, cy0, back in ((tx - 0.5, ty + 0.4, "x-"), (tx + 0.3, ty - 0.5, "y-")):
        b.box([cx0, cy0, 0.42], [cx0 + 0.42, cy0 + 0.42, 0.46], c["chair"])
        for dx, dy in ((0.02, 0.02), (0.36, 0.02), (0.02, 0.36), (0.36, 0.36)):
            b.box(
                [cx0 + dx, cy0 + dy, 0],
                [cx0 + dx + 0.04, cy0 + dy + 0.04, 0.42],
                c["chair"],
                skip=("z-", "z+"),
            )
        if back == "x-":
            b.box([cx0, cy0, 0.46], [cx0 + 0.04, cy0 + 0.42, 0.9], c["chair"], skip=("z-",))
        else:
            b.box([cx0, cy0, 0.46], [cx0 + 0.42, cy0 + 0.04, 0.9], c["chair"], skip=("z-",))
    # shelf against the south wall (y = 0): sides, boards, back
    sx = 2.0 + jit()
    b.box([sx, 0.0, 0], [sx + 0.04, 0.4, 1.8], c["shelf"], skip=("z-", "y-"))
    b.box([sx + 1.16, 0.0, 0], [sx + 1.2, 0.4, 1.8], c["shelf"], skip=("z-", "y-"))
    b.box([sx + 0.04, 0.0, 0], [sx + 1.16, 0.02, 1.8], c["shelf"], skip=("z-", "y-"))
    for z in (0.0, 0.45, 0.9, 1.35, 1.76):
        b.box([sx + 0.04, 0.02, z], [sx + 1.16, 0.4, z + 0.04], c["shelf"], skip=("z-", "y-"))
    # cabinet next to it
    b.box([sx + 1.6, 0.0, 0], [sx + 2.4, 0.5, 0.9], c["cabinet"], skip=("z-", "y-"))
    # door in the south wall near the east corner
    b.box([lx - 1.2, 0.0, 0], [lx - 0.3, 0.03, 2.05], c["door"], skip=("z-", "y-"))
    # floor lamp in the north-east corner
    lxp, lyp = lx - 0.45, ly - 0.45
    b.cylinder(lxp, lyp, 0.0, 0.03, 0.18, c["lamp"])
    b.cylinder(lxp, lyp, 0.03, 1.45, 0.025, c["lamp"], segments=12)
    b.cylinder(lxp, lyp, 1.45, 1.75, 0.2, c["lamp"])
    # rug in the middle of the floor
    rx, ry = lx / 2 - 1.0 + jit(), ly / 2 - 0.7 + jit()
    b.box([rx, ry, 0], [rx + 2.0, ry + 1.4, 0.01], c["rug"], skip=("z-",))

    verts, normals, tris, tri_labels = b.build()
    vertex_labels = np.empty(len(verts), dtype=np.int64)
    vertex_labels[tris.ravel()] = np.repeat(tri_labels, 3)

    n_cls = len(CLASSES)
    trng = np.random.default_rng([seed, 23])
    dirs = trng.normal(size=(n_cls, N_WAVES, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    freq = trng.uniform(0.5, 4.0, size=(n_cls, N_WAVES, 1))  # cycles per metre
    amp = trng.uniform(0.015, 0.04, size=(n_cls, N_WAVES, 3))
    amp += trng.uniform(0.02, 0.05, size=(n_cls, N_WAVES, 1))  # mostly luminance
    albedo = np.array([_ALBEDO[name] for name, _ in CLASSES])
    albedo = np.clip(albedo * trng.uniform(0.9, 1.1, size=(n_cls, 1)), 0.05, 0.95)
    return Room(
        size=np.array([lx, ly, lz]),
        vertices=verts,
        normals=normals,
        triangles=tris,
        tri_labels=tri_labels,
        vertex_labels=vertex_labels,
        light=np.array([lx / 2 + 0.3, ly / 2 - 0.2, lz - 0.3]),
        wave_k=dirs * freq,
        wave_phase=trng.uniform(0, 2 * np.pi, size=(n_cls, N_WAVES)),
        wave_amp=amp,
        albedo=albedo,
    )
