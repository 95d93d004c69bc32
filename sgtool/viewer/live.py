"""The viewer fed by a running SLAM pipeline (``sgtool slam ... --view``).

:class:`LiveView` is the pipeline's per-frame callback: it moves the "current camera" frustum
every frame (one small message) and redraws the map and trajectories every ``every`` frames
and after the last frame. The pipeline is only read, never changed.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from sgtool.viewer.scene import (
    EST_COLOR,
    GT_COLOR,
    MapScene,
    Trajectory,
    camera_shape,
    gt_in_map_frame,
    scene_from_arrays,
)


def scene_from_pipeline(pipe) -> MapScene:
    """The :class:`MapScene` of a :class:`~sgtool.slam.pipeline.SlamPipeline`'s current state
    (map, class labels from its classifier, estimated poses with keyframes, ground truth when
    every processed frame has it)."""
    gmap = pipe.gmap
    with torch.no_grad():
        centres = gmap.means.detach().cpu().numpy()
        radii = gmap.radii.detach().cpu().numpy()
        rgb = gmap.rgb.detach().cpu().numpy()
        opacity = gmap.opacity.detach().cpu().numpy()
        labels = None
        if pipe.classifier is not None and len(gmap):
            emb = gmap.embeddings.detach()
            labels = pipe.classifier(emb.float()).argmax(-1).cpu().numpy()
    names, colors = None, None
    if getattr(pipe.semantics, "enabled", False):
        names = pipe.sequence.class_names
        classes = getattr(pipe.sequence, "classes", None)
        if names and classes is not None and getattr(classes, "colors", None):
            colors = [tuple(int(x) for x in c) for c in classes.colors]
    est = pipe.estimated_c2w()
    trajs = [Trajectory("estimated", est, [kf.frame_index for kf in pipe.keyframes], EST_COLOR)]
    gt = pipe.gt_c2w()
    if gt is not None and len(gt):
        trajs.append(Trajectory("ground truth", gt_in_map_frame(est, gt), [], GT_COLOR))
    aspect, fov_y = camera_shape(pipe.camera)
    return scene_from_arrays(
        centres, radii, rgb, opacity, labels, names, colors, trajs, (), aspect, fov_y
    )


class LiveView:
    """Per-frame SLAM callback ``(pipeline, frame_stats) -> None`` that updates a viewer.

    Args:
        viewer: a started :class:`~sgtool.viewer.server.MapViewer`.
        every: redraw the map and trajectories every this many frames (>= 1).

    Attributes:
        seconds: total time spent in the callback (to report the viewer's overhead).
        updates: how many full redraws were sent.
    """

    def __init__(self, viewer, every: int = 10) -> None:
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.viewer = viewer
        self.every = int(every)
        self.seconds = 0.0
        self.updates = 0

    def __call__(self, pipe, st) -> None:
        t0 = time.perf_counter()
        last = pipe.next_frame >= len(pipe)
        if pipe.initialised and (st.index % self.every == 0 or last):
            self.push(pipe)
        if pipe.poses:
            self.viewer.show_current_pose(np.asarray(pipe.poses[-1]))
        self.seconds += time.perf_counter() - t0

    def push(self, pipe) -> None:
        """Redraw everything from the pipeline's current state."""
        self.viewer.show(scene_from_pipeline(pipe))
        self.updates += 1
