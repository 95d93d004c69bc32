"""The viser server that shows a :class:`~sgtool.viewer.scene.MapScene` in a web browser.

Scene tree (viser node names)::

    /map/class_<c>            Gaussian splats of class c (/map/all without semantics)
    /traj/<name>/path         the camera path as line segments
    /traj/<name>/f<i>         frame i as a camera frustum (keyframes in red); click to fly there
    /traj/current             the latest SLAM pose (live mode)
    /loops/edges              pose-graph loop edges (RUN/posegraph.json) as line segments
    /objects/<id>             object boxes (wireframe, class colour) with a label

GUI: colour mode (rgb / semantic class colours), a checkbox per class present in the map, and
layer checkboxes (estimated / ground-truth trajectory, loop edges, objects). Every GUI callback
is a method (:meth:`MapViewer.set_color_mode`, :meth:`set_class_visible`, ...) so scripts and
tests can drive the viewer exactly as a click does.
"""

from __future__ import annotations

import contextlib
import io
import logging
import socket
import threading
from collections.abc import Callable, Iterator

import numpy as np

from sgtool.errors import SgtoolError
from sgtool.viewer.scene import (
    COLOR_MODES,
    CURRENT_COLOR,
    KEYFRAME_COLOR,
    LOOP_COLOR,
    MapScene,
    Trajectory,
    c2w_to_wxyz_position,
    frames_to_draw,
)

log = logging.getLogger(__name__)

COLOR_LABELS = {"rgb": "colour", "semantic": "semantic classes"}
DEFAULT_MAX_FRUSTUMS = 60
#: the layer (and checkbox) of the pose graph's loop edges
LOOP_LAYER = "loop edges"
#: box colour of objects whose class is unknown
OBJECT_COLOR = (255, 200, 0)


class ViewerError(SgtoolError):
    """The viewer cannot start (viser missing, port taken)."""


def check_port_free(host: str, port: int) -> None:
    """Raise :class:`ViewerError` naming ``port`` when a server could not bind ``host:port``.

    viser itself would silently take the next free port; sgtool prints the URL it was asked
    for, so a taken port is an error. ``SO_REUSEADDR`` is set as asyncio's server does, so a
    port in TIME_WAIT counts as free."""
    if port == 0:
        return
    if not 0 < port < 65536:
        raise ViewerError(f"--port {port} is not a TCP port; use 1-65535 (or 0 for any free port)")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ViewerError(f"--host {host}: unknown host ({exc}); use e.g. 127.0.0.1") from exc
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            raise ViewerError(
                f"port {port} on {host} is in use ({exc.strerror}); pass another --port"
            ) from exc


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Swallow what viser prints to stdout (its URL panel, "Server stopped")."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def _import_viser():
    try:
        import viser
    except ImportError as exc:
        raise ViewerError(
            "the viewer needs viser, which is not installed; install it with "
            "`pip install 'sgtool[viz]'` (or `pip install viser`)"
        ) from exc
    return viser


def fly_to(camera, c2w: np.ndarray, fov_y: float | None = None) -> None:
    """Move a viser client camera to the pose ``c2w`` [4, 4] (OpenCV axes, like viser's) and,
    when given, to the vertical field of view ``fov_y`` (radians): the view through it."""
    wxyz, position = c2w_to_wxyz_position(c2w)
    camera.wxyz = wxyz
    camera.position = position
    if fov_y is not None:
        camera.fov = float(fov_y)


class MapViewer:
    """A running viser server showing one map, with the GUI described in the module docstring.

    Args:
        host: interface to bind (127.0.0.1: this machine only).
        port: TCP port; 0 picks a free one (see :attr:`port`).
        max_frustums: at most this many frustums per trajectory (keyframes first).
        title: shown at the top of the GUI panel.

    Raises:
        ViewerError: viser not installed, or the port is in use.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        max_frustums: int = DEFAULT_MAX_FRUSTUMS,
        title: str = "sgtool",
    ) -> None:
        viser = _import_viser()
        check_port_free(host, port)
        # browsers' speculative connections end handshakes early; websockets logs each one
        logging.getLogger("websockets.server").setLevel(logging.CRITICAL)
        with _quiet():  # viser prints its own URL box; the CLI prints one line instead
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        if port != 0 and self.server.get_port() != port:  # lost a race for the port
            self.stop()
            raise ViewerError(f"port {port} on {host} is in use; pass another --port")
        self.host = host
        self.port = int(self.server.get_port())
        self.max_frustums = int(max_frustums)
        self.scene: MapScene | None = None
        self.color_mode = "rgb"
        self.class_visible: dict[int, bool] = {}
        self.layer_visible = {"estimated": True, "ground truth": True, "objects": True}
        self._lock = threading.RLock()
        self._splat_nodes: dict[int, object] = {}
        self._layer_nodes: dict[str, object] = {}
        self._current = None
        self._scale: float | None = None
        self._class_boxes: dict[int, object] = {}
        self._layer_boxes: dict[str, object] = {}
        self._frustum_names: set[str] = set()
        self._object_names: set[str] = set()
        self._loop_node = None  # the /loops/edges line segments, when drawn
        self._framed = False
        gui = self.server.gui
        # no share button: it would open a tunnel through viser's public relay
        gui.configure_theme(show_logo=False, show_share_button=False)
        gui.add_markdown(f"**{title}**")
        self._info = gui.add_markdown("")
        self._color = gui.add_dropdown(
            "Colour by", tuple(COLOR_LABELS[m] for m in COLOR_MODES), initial_value="colour"
        )
        self._color.on_update(lambda _: self.set_color_mode(self._mode_of(self._color.value)))
        self._layers_folder = gui.add_folder("Layers")
        self._classes_folder = gui.add_folder("Classes")

    # ------------------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}/"

    @staticmethod
    def _mode_of(label: str) -> str:
        return next(m for m, lab in COLOR_LABELS.items() if lab == label)

    def stop(self) -> None:
        """Stop the server and its threads."""
        with _quiet():
            self.server.stop()

    def num_clients(self) -> int:
        return len(self.server.get_clients())

    # the whole scene --------------------------------------------------------------------------
    def show(self, scene: MapScene) -> None:
        """Draw ``scene`` (replacing what was shown); the GUI keeps its choices."""
        with self._lock:
            self.scene = scene
            self._sync_gui(scene)
            self._draw_splats()
            for traj in scene.trajectories:
                self._draw_trajectory(traj)
            self._draw_loop_edges()
            self._draw_objects()
            if not self._framed:
                self._frame_view(scene)
                self._framed = True
            self._info.content = self._info_text(scene)

    def _info_text(self, scene: MapScene) -> str:
        lines = [f"{len(scene):,} Gaussians"]
        for t in scene.trajectories:
            lines.append(f"{t.name}: {len(t.c2w)} frames, {len(t.keyframes)} keyframes")
        if len(scene.loop_edges):
            lines.append(f"{len(scene.loop_edges)} loop edges")
        if scene.objects:
            lines.append(f"{len(scene.objects)} objects")
        return "  \n".join(lines)

    def _frame_view(self, scene: MapScene) -> None:
        up = scene.up_direction()
        self.server.scene.set_up_direction(tuple(float(x) for x in up))
        centre, size = scene.centre_and_extent()
        est = scene.trajectories[0].c2w if scene.trajectories else np.zeros((0, 4, 4))
        if len(est):  # behind and above the first camera, looking at the map's centre
            eye = est[0, :3, 3] - 0.35 * size * est[0, :3, 2] + 0.25 * size * up
        else:
            eye = centre + np.array([0.8, -0.8, 0.6]) * size
        self.server.initial_camera.position = tuple(float(x) for x in eye)
        self.server.initial_camera.look_at = tuple(float(x) for x in centre)
        self.server.initial_camera.up = tuple(float(x) for x in up)

    # GUI --------------------------------------------------------------------------------------
    def _sync_gui(self, scene: MapScene) -> None:
        """Create the class and layer checkboxes that the scene needs and do not exist yet."""
        self._color.disabled = not scene.has_semantics
        for cid in sorted(scene.groups()):
            if cid in self._class_boxes or not scene.has_semantics:
                continue
            self.class_visible.setdefault(cid, True)
            with self._classes_folder:
                box = self.server.gui.add_checkbox(
                    scene.class_name(cid), self.class_visible[cid], order=cid if cid >= 0 else 1e6
                )
            box.on_update(lambda ev, c=cid: self.set_class_visible(c, bool(ev.target.value)))
            self._class_boxes[cid] = box
        names = [t.name for t in scene.trajectories]
        names += [LOOP_LAYER] if len(scene.loop_edges) else []
        names += ["objects"] if scene.objects else []
        for name in names:
            if name in self._layer_boxes:
                continue
            self.layer_visible.setdefault(name, True)
            with self._layers_folder:
                box = self.server.gui.add_checkbox(
                    name if name in ("objects", LOOP_LAYER) else f"{name} trajectory",
                    self.layer_visible[name],
                )
            box.on_update(lambda ev, n=name: self.set_layer_visible(n, bool(ev.target.value)))
            self._layer_boxes[name] = box

    def set_color_mode(self, mode: str) -> None:
        """Colour the splats by ``mode`` (``rgb`` or ``semantic``); the dropdown's callback."""
        if mode not in COLOR_MODES:
            raise ValueError(f"unknown colour mode {mode!r}; use one of {COLOR_MODES}")
        with self._lock:
            if mode == self.color_mode:
                return
            self.color_mode = mode
            if self._mode_of(self._color.value) != mode:
                self._color.value = COLOR_LABELS[mode]  # calls back here; returns above
            self._draw_splats()

    def set_class_visible(self, class_id: int, visible: bool) -> None:
        """Show or hide the splats of one class; the class checkbox's callback."""
        self._set_visible(
            self.class_visible, self._class_boxes, self._splat_nodes, class_id, visible
        )

    def set_layer_visible(self, name: str, visible: bool) -> None:
        """Show or hide a trajectory (by its name) or ``objects``."""
        self._set_visible(self.layer_visible, self._layer_boxes, self._layer_nodes, name, visible)

    def _set_visible(self, state: dict, boxes: dict, nodes: dict, key, visible: bool) -> None:
        """Record ``key``'s visibility, tick its checkbox to match (its callback then returns
        here with nothing to change) and show or hide its scene node."""
        with self._lock:
            state[key] = visible
            box = boxes.get(key)
            if box is not None and box.value != visible:
                box.value = visible
            node = nodes.get(key)
            if node is not None:
                node.visible = visible

    # drawing ----------------------------------------------------------------------------------
    def _draw_splats(self) -> None:
        scene = self.scene
        if scene is None:
            return
        groups = scene.groups() if scene.has_semantics else {-1: np.arange(len(scene))}
        groups = {c: idx for c, idx in groups.items() if len(idx)}
        for cid in set(self._splat_nodes) - set(groups):
            self._splat_nodes.pop(cid).remove()
        for cid, idx in groups.items():
            name = f"/map/class_{cid}" if scene.has_semantics and cid >= 0 else "/map/all"
            if scene.has_semantics and cid < 0:
                name = "/map/unlabelled"
            self._splat_nodes[cid] = self.server.scene.add_gaussian_splats(
                name,
                centers=scene.centres[idx],
                covariances=scene.covariances(idx),
                rgbs=scene.colors(self.color_mode, idx),
                opacities=scene.opacity[idx, None],
                visible=self.class_visible.get(cid, True),
            )

    def _layer_node(self, name: str, path: str):
        node = self._layer_nodes.get(name)
        if node is None:
            node = self.server.scene.add_frame(
                path, show_axes=False, visible=self.layer_visible.get(name, True)
            )
            self._layer_nodes[name] = node
        return node

    def _frustum_scale(self) -> float:
        """Frustum size in metres: 3 % of the first scene's extent (fixed afterwards, so live
        redraws neither recompute it nor make the cameras jump)."""
        if self._scale is None:
            assert self.scene is not None
            _, size = self.scene.centre_and_extent()
            self._scale = float(np.clip(0.03 * size, 0.01, 0.5))
        return self._scale

    def _draw_trajectory(self, traj: Trajectory) -> None:
        assert self.scene is not None
        key = traj.name.replace(" ", "_")
        root = f"/traj/{key}"
        self._layer_node(traj.name, root)
        c2w = np.asarray(traj.c2w)
        if len(c2w) >= 2:
            pts = c2w[:, :3, 3].astype(np.float32)
            seg = np.stack([pts[:-1], pts[1:]], axis=1)  # [T-1, 2, 3]
            self.server.scene.add_line_segments(
                f"{root}/path", seg, np.asarray(traj.color, np.uint8), thickness=2.0,
                thickness_units="screen",
            )  # fmt: skip
        keep = frames_to_draw(len(c2w), traj.keyframes, self.max_frustums)
        kfs = set(traj.keyframes)
        scale = self._frustum_scale()
        names = set()
        for i in keep:
            name = f"{root}/f{i}"
            names.add(name)
            wxyz, pos = c2w_to_wxyz_position(c2w[i])
            is_kf = i in kfs
            fr = self.server.scene.add_camera_frustum(
                name,
                fov=self.scene.fov_y,
                aspect=self.scene.aspect,
                scale=scale * (1.3 if is_kf else 1.0),
                thickness=2.5 if is_kf else 1.5,
                thickness_units="screen",
                color=KEYFRAME_COLOR if is_kf else traj.color,
                wxyz=wxyz,
                position=pos,
            )
            fr.on_click(self._on_frustum_click(c2w[i].copy()))
        for stale in {n for n in self._frustum_names if n.startswith(root + "/")} - names:
            self.server.scene.remove_by_name(stale)
        self._frustum_names = {n for n in self._frustum_names if not n.startswith(root + "/")}
        self._frustum_names |= names

    def _on_frustum_click(self, c2w: np.ndarray) -> Callable:
        fov = self.scene.fov_y if self.scene is not None else None

        def cb(event) -> None:
            if event.client is not None:
                fly_to(event.client.camera, c2w, fov)

        return cb

    def show_current_pose(self, c2w: np.ndarray) -> None:
        """Draw (or move) the live SLAM camera ``/traj/current`` to ``c2w`` [4, 4]."""
        with self._lock:
            wxyz, pos = c2w_to_wxyz_position(c2w)
            if self._current is None:
                scale = self._frustum_scale() * 1.6 if self.scene is not None else 0.1
                aspect = self.scene.aspect if self.scene is not None else 4 / 3
                fov = self.scene.fov_y if self.scene is not None else 1.0
                self._current = self.server.scene.add_camera_frustum(
                    "/traj/current", fov=fov, aspect=aspect, scale=scale, thickness=3.0,
                    thickness_units="screen", color=CURRENT_COLOR, wxyz=wxyz, position=pos,
                )  # fmt: skip
            else:
                self._current.wxyz = wxyz
                self._current.position = pos

    def _draw_loop_edges(self) -> None:
        """The scene's loop edges under /loops (removed when a redraw has none)."""
        assert self.scene is not None
        segs = np.asarray(self.scene.loop_edges, np.float32).reshape(-1, 2, 3)
        if not len(segs):
            if self._loop_node is not None:
                self.server.scene.remove_by_name("/loops/edges")
                self._loop_node = None
            return
        self._layer_node(LOOP_LAYER, "/loops")
        self._loop_node = self.server.scene.add_line_segments(
            "/loops/edges", segs, np.asarray(LOOP_COLOR, np.uint8), thickness=3.0,
            thickness_units="screen",
        )  # fmt: skip

    def _draw_objects(self) -> None:
        assert self.scene is not None
        scene = self.scene
        if not scene.objects and not self._object_names:
            return
        self._layer_node("objects", "/objects")
        names = set()
        for ob in scene.objects:
            name = f"/objects/o{ob.id}"
            names.add(name)
            known = 0 <= ob.class_id < len(scene.class_colors) - 1
            c = scene.class_colors[ob.class_id] if known else OBJECT_COLOR
            pose = np.eye(4)
            pose[:3, :3] = ob.rotation
            wxyz, _ = c2w_to_wxyz_position(pose)
            self.server.scene.add_box(
                name, color=tuple(int(x) for x in c), dimensions=tuple(ob.extent),
                wireframe=True, wxyz=wxyz, position=tuple(ob.centre),
            )  # fmt: skip
            label = ob.class_name or f"object {ob.id}"
            self.server.scene.add_label(f"{name}/label", f"{label} #{ob.id}", position=(0, 0, 0))
        for stale in self._object_names - names:
            self.server.scene.remove_by_name(stale)
        self._object_names = names
