"""`sgtool slam ... --view`: the live viewer is fed during a (tiny) real SLAM run, stays up
after it until Ctrl-C, and a taken port stops the command before any frame is processed."""

from __future__ import annotations

import socket
import urllib.request

import pytest

pytest.importorskip("viser", reason="the viewer needs viser (pip install 'sgtool[viz]')")

FAST = ["--set", "tracking.iterations=3", "--set", "mapping.iterations=3",
        "--set", "mapping.first_iterations=5"]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    from sgtool.synth import SynthConfig, write_scene

    path = tmp_path_factory.mktemp("synth") / "s"
    write_scene(path, SynthConfig(frames=3, width=96, height=72, seed=3))
    return path


@pytest.mark.slow
def test_slam_view_feeds_the_viewer_and_lingers_until_ctrl_c(
    sgtool_cli, monkeypatch, tiny_scene, tmp_path
):
    import sgtool.commands.slam as slam_cmd
    import sgtool.commands.view as view_cmd

    started = []
    original = slam_cmd.start_live_view
    monkeypatch.setattr(
        slam_cmd, "start_live_view", lambda *a: started.append(original(*a)) or started[-1]
    )
    seen = {}

    def fake_serve_forever() -> None:  # the run is over: look at the viewer, then "Ctrl-C"
        live = started[0]
        seen["updates"] = live.updates
        seen["classes"] = sorted(live.viewer._splat_nodes)
        seen["frames"] = len(live.viewer.scene.trajectories[0].c2w)
        seen["current"] = live.viewer._current is not None
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(live.viewer.url, timeout=20) as r:
            seen["status"] = r.status
        raise KeyboardInterrupt

    monkeypatch.setattr(view_cmd, "serve_forever", fake_serve_forever)
    code, out, err = sgtool_cli("slam", str(tiny_scene), "--out",
                          str(tmp_path / "r"), *FAST, "--view", "--port", "0",
                          "--view-every", "2")  # fmt: skip
    assert code == 0, err
    assert "live viewer at http://127.0.0.1:" in err
    assert "viewer redraws" in err and "the viewer stays at" in err
    assert err.strip().endswith("viewer stopped")
    assert seen["updates"] == 2  # frame 0 and frame 2 (every 2nd, also the last)
    assert seen["frames"] == 3 and seen["current"] and seen["status"] == 200
    assert len(seen["classes"]) >= 2  # the synthetic room's classes, one splat node each
    assert (tmp_path / "r" / "checkpoint.pt").is_file()


def test_slam_view_port_in_use_fails_before_slam(sgtool_cli, tiny_scene, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code, _, err = sgtool_cli("slam", str(tiny_scene), "--out",
                            str(tmp_path / "r"), "--view", "--port", str(port))  # fmt: skip
    assert code == 2 and err.strip() == (
        f"error: port {port} on 127.0.0.1 is in use (Address already in use); pass another --port"
    )
    assert not (tmp_path / "r").exists()
    code, _, err = sgtool_cli("slam", str(tiny_scene), "--view", "--port", "0",
                        "--view-every", "0")  # fmt: skip
    assert code == 2 and "--view-every must be at least 1" in err
