"""The viser server in-process: scene nodes, GUI callbacks, ports, the live SLAM hook."""

from __future__ import annotations

import json
import socket
import urllib.request
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from sgtool.run_folder import load_run
from sgtool.viewer.scene import c2w_to_wxyz_position, scene_from_run

from ..export.make_run import classifier_for, corner_run, corner_scene
from .test_scene import OBJECTS

pytest.importorskip("viser", reason="the viewer needs viser (pip install 'sgtool[viz]')")

from sgtool.viewer.server import MapViewer, ViewerError, check_port_free, fly_to  # noqa: E402


def _get(url: str) -> tuple[int, bytes]:
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    with opener.open(url, timeout=20) as r:
        return r.status, r.read()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    run_dir, _ = corner_run(tmp_path_factory.mktemp("srv") / "run")
    (run_dir / "objects.json").write_text(json.dumps({"objects": OBJECTS}))
    return scene_from_run(load_run(run_dir))


@pytest.fixture
def viewer():
    v = MapViewer(port=0)
    yield v
    v.stop()


def test_show_builds_splats_gui_trajectories_and_objects(viewer, scene):
    viewer.show(scene)
    assert viewer.url == f"http://127.0.0.1:{viewer.port}/" and viewer.port > 0
    status, body = _get(viewer.url)
    assert status == 200 and b"<html" in body.lower()
    # one splat node per class, with that class's Gaussians
    assert sorted(viewer._splat_nodes) == [0, 1]
    assert set(viewer._class_boxes) == {0, 1}
    assert [viewer._class_boxes[c].label for c in (0, 1)] == ["floor", "wall"]
    assert set(viewer._layer_boxes) == {"estimated", "ground truth", "objects"}
    # 3 frames each: every frame is drawn; objects are boxes at their obb
    assert {n for n in viewer._frustum_names if "/estimated/" in n} == {
        "/traj/estimated/f0",
        "/traj/estimated/f1",
        "/traj/estimated/f2",
    }
    assert viewer._object_names == {"/objects/o3", "/objects/o4"}
    # the view starts looking at the map's centre, with the cameras' up
    cam = viewer.server.initial_camera
    centre, _ = scene.centre_and_extent()
    np.testing.assert_allclose(cam.look_at, centre, atol=1e-6)
    assert cam.up[2] > 0.8


def test_gui_callbacks_switch_colours_and_hide_classes(viewer, scene):
    viewer.show(scene)
    floor = viewer._splat_nodes[0]
    # the dropdown's value change runs the same callback a click does
    viewer._color.value = "semantic classes"
    assert viewer.color_mode == "semantic"
    assert viewer._splat_nodes[0] is not floor  # re-sent with the class colours
    viewer.set_color_mode("rgb")
    assert viewer._color.value == "colour"
    viewer._class_boxes[0].value = False  # untick "floor"
    assert viewer.class_visible[0] is False and viewer._splat_nodes[0].visible is False
    assert viewer._splat_nodes[1].visible is True
    viewer.set_layer_visible("ground truth", False)
    assert viewer._layer_boxes["ground truth"].value is False
    assert viewer._layer_nodes["ground truth"].visible is False
    # a redraw keeps the choices
    viewer.show(scene)
    assert viewer._splat_nodes[0].visible is False and viewer._class_boxes[0].value is False
    with pytest.raises(ValueError, match="colour mode"):
        viewer.set_color_mode("depth")


def test_clicking_a_frustum_flies_the_camera_there(viewer, scene):
    viewer.show(scene)
    c2w = scene.trajectories[0].c2w[1]
    cam = SimpleNamespace(wxyz=None, position=None, fov=None)
    viewer._on_frustum_click(c2w)(SimpleNamespace(client=SimpleNamespace(camera=cam)))
    wxyz, pos = c2w_to_wxyz_position(c2w)
    np.testing.assert_allclose(cam.wxyz, wxyz)
    np.testing.assert_allclose(cam.position, pos)
    assert cam.fov == pytest.approx(2 * np.arctan(60 / 125.0))  # the run camera's vertical fov
    viewer._on_frustum_click(c2w)(SimpleNamespace(client=None))  # no client: nothing to move
    other = SimpleNamespace(wxyz=None, position=None, fov=0.5)
    fly_to(other, np.eye(4))
    np.testing.assert_allclose(other.wxyz, [1, 0, 0, 0])
    assert other.fov == 0.5  # unchanged without a field of view


def test_a_port_in_use_is_an_error_naming_it():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ViewerError, match=f"port {port} on 127.0.0.1 is in use"):
            check_port_free("127.0.0.1", port)
        with pytest.raises(ViewerError, match=f"port {port}"):
            MapViewer(port=port)
    with pytest.raises(ViewerError, match="not a TCP port"):
        check_port_free("127.0.0.1", 70000)
    check_port_free("127.0.0.1", 0)


class _Pipe(SimpleNamespace):
    def __len__(self) -> int:
        return self.n


def _fake_pipeline(n_frames: int, done: int) -> _Pipe:
    """A SlamPipeline stand-in with the attributes the live hook reads."""
    from sgtool.geometry.camera import Camera

    s = corner_scene(spacing=0.1)
    poses = [s.c2w[i % 3] for i in range(done)]
    return _Pipe(
        gmap=s.gmap,
        classifier=classifier_for(s.gmap.num_features, 2),
        semantics=SimpleNamespace(enabled=True),
        sequence=SimpleNamespace(
            class_names=["floor", "wall"], classes=SimpleNamespace(colors=[(1, 2, 3), (4, 5, 6)])
        ),
        keyframes=[SimpleNamespace(frame_index=0)],
        poses=poses,
        estimated_c2w=lambda: np.stack(poses),
        gt_c2w=lambda: np.stack(poses),
        camera=Camera(160, 120, 125.0, 125.0, 79.5, 59.5),
        initialised=True,
        next_frame=done,
        n=n_frames,
    )


def test_live_view_redraws_every_n_frames_and_moves_the_current_camera(viewer):
    from sgtool.viewer.live import LiveView, scene_from_pipeline

    live = LiveView(viewer, every=3)
    for i in range(5):
        pipe = _fake_pipeline(5, i + 1)
        live(pipe, SimpleNamespace(index=i))
    assert live.updates == 3  # frames 0 and 3, and the last frame (4)
    assert viewer._current is not None
    wxyz, pos = c2w_to_wxyz_position(pipe.poses[-1])
    np.testing.assert_allclose(viewer._current.position, pos)
    np.testing.assert_allclose(viewer._current.wxyz, wxyz)
    sc = scene_from_pipeline(pipe)
    assert len(sc) == len(pipe.gmap) and sorted(sc.groups()) == [0, 1]
    np.testing.assert_array_equal(sc.class_colors[:2], [[1, 2, 3], [4, 5, 6]])
    assert [t.name for t in sc.trajectories] == ["estimated", "ground truth"]
    with torch.no_grad():
        want = pipe.classifier(pipe.gmap.embeddings).argmax(-1).numpy()
    np.testing.assert_array_equal(sc.labels, want)
    with pytest.raises(ValueError, match="every"):
        LiveView(viewer, every=0)
