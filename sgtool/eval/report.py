"""The visual report of ``sgtool eval``: RUN/report/ with plots, an image grid and report.md.

trajectory.png   top view (the two axes of largest ground-truth spread), ground truth as a
                 thin black line over the aligned estimate's points, coloured by ATE (cm)
per_frame.png    ATE per frame, PSNR and mIoU per evaluated frame (tracked / held-out)
grid.png         per sample frame: GT | render | depth error | GT labels | rendered labels,
                 with a legend of the classes shown
per_frame.json   the per-frame numbers behind the curves
report.md        the headline numbers and links to the images
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from sgtool.eval.protocol import EvalResult
from sgtool.eval.views import colorize_labels
from sgtool.metrics.figures import plot_trajectory as draw_trajectory
from sgtool.metrics.figures import pyplot, save_png, top_view_axes  # noqa: F401 - re-export
from sgtool.run_folder import atomic_write_text, json_safe


def _plt():
    return pyplot()


def _save(fig, path: Path) -> None:
    save_png(fig, path)


def plot_trajectory(result: EvalResult, path: Path) -> bool:
    t = result.trajectory
    if not t:
        return False
    draw_trajectory(path, t["est"], t["gt"], t["err_cm"])
    return True


def plot_per_frame(result: EvalResult, path: Path) -> bool:
    frames = result.per_frame.get("frames", {})
    ate_cm = result.per_frame.get("ate_cm", {})
    has_sem = any(r.get("miou") is not None for recs in frames.values() for r in recs.values())
    rows = [("ATE (cm)", None), ("PSNR (dB)", "psnr_db")] + (
        [("mIoU (%)", "miou")] if has_sem else []
    )
    if not ate_cm and not any(frames.values()):
        return False
    plt = _plt()
    fig, axes = plt.subplots(len(rows), 1, figsize=(7, 2.2 * len(rows)), sharex=True, squeeze=False)
    for ax, (label, key) in zip(axes[:, 0], rows, strict=True):
        if key is None:
            if ate_cm:
                xs = sorted(int(k) for k in ate_cm)
                ax.plot(xs, [ate_cm[k] for k in xs], "-", color="C0")
        else:
            for kind, style in (("tracked", "o-"), ("holdout", "s"), ("novel", None)):
                recs = frames.get(kind, {})
                if not recs or style is None:
                    continue
                xs = sorted(int(k) for k in recs)
                ys = [recs[str(x)][key] if recs[str(x)][key] is not None else math.nan for x in xs]
                ax.plot(xs, ys, style, ms=4, label=kind)
            ax.legend(loc="best", fontsize=7)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("frame")
    _save(fig, path)
    plt.close(fig)
    return True


def plot_grid(result: EvalResult, path: Path) -> bool:
    if not result.samples:
        return False
    plt = _plt()
    sem = result.palette is not None and any(s.labels is not None for s in result.samples)
    cols = ["ground truth", "render", "depth error (grey: no GT)"] + (
        ["GT labels", "rendered labels"] if sem else []
    )
    n = len(result.samples)
    h, w = result.samples[0].rgb.shape[:2]
    fig, axes = plt.subplots(n, len(cols), figsize=(2.4 * len(cols), 2.4 * n * h / w + 1.0),
                             squeeze=False)  # fmt: skip
    vmax = max(
        (float(np.nanpercentile(s.depth_err_cm, 95)) for s in result.samples
         if np.isfinite(s.depth_err_cm).any()), default=1.0,
    )  # fmt: skip
    import matplotlib

    # grey: no ground-truth depth (with_extremes: set_bad is deprecated in matplotlib 3.11)
    cmap = matplotlib.colormaps["magma"].with_extremes(bad="0.6")
    shown: set[int] = set()
    for r, s in enumerate(result.samples):
        imgs = [s.gt_rgb, s.rgb]
        for c, img in enumerate(imgs):
            axes[r, c].imshow(np.clip(img, 0, 1))
        im = axes[r, 2].imshow(s.depth_err_cm, cmap=cmap, vmin=0, vmax=max(vmax, 1e-3))
        if sem:
            for c, lab in ((3, s.gt_labels), (4, s.labels)):
                if lab is not None:
                    axes[r, c].imshow(colorize_labels(lab, result.palette))
                    shown.update(int(x) for x in np.unique(lab) if 0 <= x < len(result.palette))
        axes[r, 0].set_ylabel(f"{s.kind} {s.index}", fontsize=8)
        for c in range(len(cols)):
            axes[r, c].set_xticks([])
            axes[r, c].set_yticks([])
            if r == 0:
                axes[r, c].set_title(cols[c], fontsize=9)
    fig.subplots_adjust(wspace=0.05, hspace=0.12)
    pos = axes[-1, 2].get_position()
    inch = 1.0 / fig.get_figheight()  # offsets in inches, whatever the number of rows
    bar_y = pos.y0 - 0.2 * inch
    cax = fig.add_axes([pos.x0, bar_y, pos.width, 0.09 * inch])
    fig.colorbar(im, cax=cax, orientation="horizontal", label="depth error (cm)")
    if sem and shown:
        from matplotlib.patches import Patch

        names = result.class_names or [str(i) for i in range(len(result.palette))]
        handles = [Patch(color=result.palette[i] / 255.0, label=names[i]) for i in sorted(shown)]
        # below the colour bar's tick labels and title (~0.4 in), not over them
        fig.legend(handles=handles, loc="upper center", ncol=min(6, len(handles)), fontsize=8,
                   bbox_to_anchor=(0.5, bar_y - 0.45 * inch), frameon=False)  # fmt: skip
    _save(fig, path)
    plt.close(fig)
    return True


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def summary_rows(m: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(section, metric name with its convention, value) rows shared by the table and report.md."""
    rows: list[tuple[str, str, str]] = []
    done, total = m.get("frames_processed"), m.get("frames_in_sequence")
    if done is not None and total is not None:
        left = " (unfinished)" if done < total else ""
        rows.append(("run", "frames processed", f"{done} of {total}{left}"))
    if m.get("ate_rmse_cm") is not None:
        rows += [
            ("trajectory", "ATE RMSE (cm)", _fmt(m["ate_rmse_cm"])),
            ("trajectory", "ATE mean (cm) = the authors' \"ATE RMSE\"", _fmt(m["ate_mean_cm"])),
            ("trajectory", "ATE median / max (cm)",
             f"{_fmt(m['ate_median_cm'])} / {_fmt(m['ate_max_cm'])}"),
            ("trajectory", "RPE trans RMSE (cm/frame)", _fmt(m.get("rpe_trans_rmse_cm"))),
            ("trajectory", "RPE rot RMSE (deg/frame)", _fmt(m.get("rpe_rot_rmse_deg"))),
        ]  # fmt: skip
    lp = m.get("eval", {}).get("lpips", "")
    scales = m.get("eval", {}).get("ms_ssim_scales", 5)
    ms_name = 'MS-SSIM = the authors\' "SSIM"'
    if scales is not None and scales < 5:
        ms_name += f" ({scales} of 5 scales: small image)"
    for prefix, title in (("", "tracked"), ("holdout_", "held-out"), ("novel_", "novel views")):
        if f"{prefix}eval_frames" not in m and not (prefix == "" and "eval_frames" in m):
            continue
        frames = m.get(f"{prefix}eval_frames") or []
        sec = f"{title}: {len(frames)} frame{'' if len(frames) == 1 else 's'}"
        rows += [
            (sec, "Depth L1 (cm)", _fmt(m.get(prefix + "depth_l1_cm"))),
            (sec, "PSNR (dB), pixels with GT depth", _fmt(m.get(prefix + "psnr_db"), 2)),
            (sec, "PSNR (dB), authors' protocol", _fmt(m.get(prefix + "psnr_paper_db"), 2)),
            (sec, "SSIM", _fmt(m.get(prefix + "ssim"))),
            (sec, ms_name, _fmt(m.get(prefix + "ms_ssim"))),
            (sec, "LPIPS (AlexNet)",
             _fmt(m.get(prefix + "lpips")) if m.get(prefix + "lpips") is not None else lp),
        ]  # fmt: skip
        if m.get(prefix + "miou") is not None:
            rows += [
                (sec, "mIoU (%), global confusion", _fmt(m[prefix + "miou"], 2)),
                (sec, "mIoU (%), per-frame mean = the authors'",
                 _fmt(m[prefix + "miou_per_frame"], 2)),
                (sec, "pixel accuracy (%)", _fmt(m[prefix + "pixel_accuracy"], 2)),
            ]  # fmt: skip
            absent = m.get(prefix + "classes_absent") or []
            if absent:
                rows.append((sec, "classes absent (left out)", ", ".join(absent)))
    return rows


def write_report(run_dir: str | Path, result: EvalResult) -> Path:
    """Write RUN/report/ (see the module docstring); returns the path of report.md."""
    out = Path(run_dir) / "report"
    out.mkdir(parents=True, exist_ok=True)
    made = {
        "trajectory.png": plot_trajectory(result, out / "trajectory.png"),
        "per_frame.png": plot_per_frame(result, out / "per_frame.png"),
        "grid.png": plot_grid(result, out / "grid.png"),
    }
    atomic_write_text(
        out / "per_frame.json", json.dumps(json_safe(result.per_frame), indent=1) + "\n"
    )
    m = result.metrics
    lines = [f"# sgtool eval report: {Path(run_dir).name}", ""]
    ev = m.get("eval", {})
    lines.append(
        f"Sequence: `{ev.get('sequence', '?')}`; tracked frames evaluated every "
        f"{ev.get('every', '?')}."
    )
    lines.append("Definitions: see docs/metrics.md. Numbers also in `../metrics.json`.")
    lines += ["", "| section | metric | value |", "| --- | --- | --- |"]
    lines += [f"| {s} | {k} | {v} |" for s, k, v in summary_rows(m)]
    for prefix, title in (("", "tracked"), ("holdout_", "held-out"), ("novel_", "novel")):
        iou = m.get(prefix + "per_class_iou")
        if iou:
            lines += ["", f"## Per-class IoU (%), {title}", "", "| class | IoU |", "| --- | --- |"]
            lines += [f"| {k} | {v:.2f} |" for k, v in iou.items()]
    titles = {"trajectory.png": "Trajectory", "per_frame.png": "Per-frame curves",
              "grid.png": "Sample frames"}  # fmt: skip
    for name, ok in made.items():
        if ok:
            lines += ["", f"## {titles[name]}", "", f"![{titles[name]}]({name})"]
    if result.warnings:
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in result.warnings]
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
