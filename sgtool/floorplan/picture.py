"""``semantic.png``: the floor plan in class colours, with a legend, axes in metres and a
scale bar. Unknown cells are dark grey; free cells are drawn in a lightened class colour
(usually the floor's), occupied cells in the full class colour with a dark outline layer."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sgtool.floorplan.occupancy import Floorplan
from sgtool.floorplan.rosmap import CODE_FREE, CODE_OCCUPIED

UNKNOWN_RGB = (60, 60, 60)
NO_CLASS_OCCUPIED_RGB = (20, 20, 20)
FREE_NO_CLASS_RGB = (235, 235, 235)


def colour_image(plan: Floorplan) -> np.ndarray:
    """[rows, cols, 3] uint8 picture of the plan (image order, row 0 = largest y)."""
    from sgtool.export.common import class_color_table

    sem = plan.semantic
    n = max(len(plan.class_names or []), int(sem.max()) + 1 if sem.size else 0)
    table = class_color_table(n, plan.class_colors).astype(np.float64)
    img = np.empty(sem.shape + (3,), dtype=np.float64)
    img[:] = UNKNOWN_RGB
    free = plan.codes == CODE_FREE
    occ = plan.codes == CODE_OCCUPIED
    col = table[np.where(sem >= 0, sem, -1)]
    img[free] = np.where(sem[free, None] >= 0, 0.45 * col[free] + 0.55 * 255, FREE_NO_CLASS_RGB)
    img[occ] = np.where(sem[occ, None] >= 0, col[occ], NO_CLASS_OCCUPIED_RGB)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def nice_scale_bar(width_m: float) -> float:
    """A round length (0.1, 0.2, 0.5, 1, 2, 5 ... m) near a fifth of ``width_m``."""
    target = width_m / 5
    base = 10 ** np.floor(np.log10(target))
    for m in (5, 2, 1):
        if m * base <= target:
            return float(m * base)
    return float(base)


def write_semantic_png(path: Path, plan: Floorplan, title: str = "") -> None:
    """Draw ``semantic.png`` (matplotlib, Agg) and write it atomically."""
    import io

    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from sgtool.export.common import class_color_table
    from sgtool.run_folder import atomic_write_bytes

    img = colour_image(plan)
    x0, x1, y0, y1 = plan.grid.extent()
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    fig, ax = plt.subplots(figsize=(8, max(3.0, 8 * aspect) + 0.5), dpi=120)
    ax.imshow(img, extent=(x0, x1, y0, y1), interpolation="nearest", origin="upper")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"semantic floor plan, {plan.grid.resolution * 100:g} cm cells")
    # scale bar, bottom left
    bar = nice_scale_bar(x1 - x0)
    bx, by = x0 + 0.04 * (x1 - x0), y0 + 0.04 * (y1 - y0)
    ax.plot([bx, bx + bar], [by, by], color="white", lw=6, solid_capstyle="butt")
    ax.plot([bx, bx + bar], [by, by], color="black", lw=3, solid_capstyle="butt")
    label = f"{bar:g} m" if bar >= 1 else f"{bar * 100:g} cm"
    ax.text(
        bx + bar / 2,
        by + 0.02 * (y1 - y0),
        label,
        ha="center",
        va="bottom",
        color="white",
        fontsize=9,
        fontweight="bold",
    )
    # legend: classes present, then unknown / no class
    present = sorted({int(c) for c in np.unique(plan.semantic) if c >= 0})
    names = list(plan.class_names or [])
    n = max(len(names), (max(present) + 1) if present else 0)
    table = class_color_table(n, plan.class_colors)
    handles = [
        Patch(color=np.asarray(table[c]) / 255, label=names[c] if c < len(names) else f"class {c}")
        for c in present
    ]
    handles.append(Patch(color=np.asarray(UNKNOWN_RGB) / 255, label="unknown"))
    handles.append(Patch(color=np.asarray(FREE_NO_CLASS_RGB) / 255, label="free, no class"))
    ax.legend(
        handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False
    )
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
