"""The native C++/OpenMP backend against the dense oracle and the tiled reference.

Values and gradients (means, radii, rgb, opacity, features, pose) must agree within 1e-4
relative (plus an absolute floor scaled to the gradient's size); float64 runs show the kernel
implements exactly the same math (agreement to ~1e-12).
"""

from __future__ import annotations

import logging
import math

import pytest
import torch

from sgtool.geometry.camera import Camera
from sgtool.geometry.se3 import pose_from_quaternion_translation
from sgtool.render import native, native_build, render, resolve_backend
from sgtool.render.bench_scene import BenchScene, make_bench_scene, random_test_scene

OUTPUTS = ("rgb", "depth", "silhouette", "features")
PARAMS = ("means", "radii", "rgb", "opacity", "features", "q", "t")
INPUTS = ("means", "radii", "rgb", "opacity", "features")

if native_build.compiler() is None:
    pytest.skip("no C++ compiler: the native backend cannot be built", allow_module_level=True)
if native.switched_off():  # the suite on the reference backend
    pytest.skip("SGTOOL_NATIVE=0 switches the native backend off", allow_module_level=True)


@pytest.fixture(scope="module", autouse=True)
def _built():
    # with a compiler present the kernel must build: failing here is a real failure
    assert native.is_available(), native._state["error"]


def _pose_leaves(scene: BenchScene) -> tuple[torch.Tensor, torch.Tensor]:
    """Quaternion + translation leaves whose pose equals the scene's w2c."""
    from sgtool.geometry.se3 import matrix_to_quaternion

    w2c = scene.w2c.detach()
    q = matrix_to_quaternion(w2c[:3, :3]).clone().requires_grad_(True)
    t = w2c[:3, 3].clone().requires_grad_(True)
    return q, t


def _run(backend: str, scene: BenchScene, seed: int = 1):
    """Render, backprop random upstream gradients of every output; return (out, grads dict)."""
    leaves = {k: getattr(scene, k).detach().clone().requires_grad_(True) for k in INPUTS}
    q, t = _pose_leaves(scene)
    w2c = pose_from_quaternion_translation(q, t)
    out = render(
        leaves["means"], leaves["radii"], leaves["rgb"], leaves["opacity"], leaves["features"],
        scene.camera, w2c, backend=backend,
    )  # fmt: skip
    g = torch.Generator().manual_seed(seed)
    loss = 0.0
    for k in OUTPUTS:
        x = getattr(out, k)
        loss = loss + (x * torch.randn(x.shape, generator=g, dtype=torch.float64).to(x.dtype)).sum()
    grads = torch.autograd.grad(loss, [*leaves.values(), q, t])
    return out, dict(zip(PARAMS, grads, strict=True))


def _assert_bitwise_equal(run_a, run_b) -> None:
    """Two _run results: every output and every gradient bit for bit the same."""
    (out_a, g_a), (out_b, g_b) = run_a, run_b
    for k in OUTPUTS:
        assert torch.equal(getattr(out_a, k), getattr(out_b, k)), k
    for k in PARAMS:
        assert torch.equal(g_a[k], g_b[k]), k


def _assert_match(scene: BenchScene, oracle: str, *, value_atol: float, grad_rel_atol: float):
    out_n, g_n = _run("native", scene)
    out_o, g_o = _run(oracle, scene)
    h, w = scene.camera.height, scene.camera.width
    assert out_n.rgb.shape == (h, w, 3)
    assert out_n.features.shape == (h, w, scene.features.shape[1])
    for k in OUTPUTS:
        torch.testing.assert_close(
            getattr(out_n, k), getattr(out_o, k), rtol=1e-4, atol=value_atol, msg=k
        )
    torch.testing.assert_close(out_n.radii_px, out_o.radii_px)
    assert torch.equal(out_n.visible, out_o.visible)
    for k in PARAMS:
        scale = float(g_o[k].abs().max()) if g_o[k].numel() else 0.0
        torch.testing.assert_close(
            g_n[k], g_o[k], rtol=1e-4, atol=grad_rel_atol * scale + 1e-12, msg=f"d/d{k}"
        )
    return out_n


@pytest.mark.parametrize(
    ("width", "height", "n", "features", "seed"),
    [(37, 23, 300, 5, 0), (61, 45, 900, 16, 1), (16, 16, 120, 3, 2), (1, 40, 30, 2, 3)],
)
def test_native_matches_dense_float64_exactly(width, height, n, features, seed):
    scene = random_test_scene(n, width, height, features, seed=seed, dtype=torch.float64)
    out = _assert_match(scene, "dense", value_atol=1e-12, grad_rel_atol=1e-10)
    assert float(out.silhouette.detach().max()) > 0.5  # the scene really covers pixels


@pytest.mark.parametrize(("width", "height", "n", "seed"), [(37, 23, 300, 4), (61, 45, 900, 5)])
def test_native_matches_dense_float32(width, height, n, seed):
    scene = random_test_scene(n, width, height, 16, seed=seed)
    _assert_match(scene, "dense", value_atol=2e-6, grad_rel_atol=2e-5)


@pytest.mark.parametrize("features", [1, 13, 25, 33, 45])
def test_every_channel_width_float32(features):
    # C = 3 + F + 1 padded to 8, 24, 32, 40, 56 floats: the unrolled AVX2 channel loops (up to
    # 40) and the generic loop beyond
    scene = random_test_scene(400, 45, 33, features, seed=20 + features)
    _assert_match(scene, "dense", value_atol=2e-6, grad_rel_atol=2e-5)


def test_no_grad_render_keeps_nothing_and_matches():
    scene = random_test_scene(300, 37, 23, 4, seed=9)
    with torch.no_grad():
        out = render(*scene.inputs(), backend="native")
    ref = render(*scene.inputs(), backend="dense")
    assert not out.rgb.requires_grad
    for k in OUTPUTS:
        torch.testing.assert_close(getattr(out, k), getattr(ref, k), rtol=1e-4, atol=2e-6)


def test_heavy_overlap_thousand_gaussians_in_one_tile():
    # 1,000 Gaussians centred inside one 16x16 tile, low opacity so many composite per pixel
    scene = random_test_scene(
        1000, 40, 30, 4, seed=6, sigma_px=(0.5, 3.0), opacity=(0.02, 0.3), margin_px=0.0,
        behind=0.0, dtype=torch.float64,
    )  # fmt: skip
    cam = scene.camera
    gen = torch.Generator().manual_seed(7)
    z = 1.0 + 3.0 * torch.rand(1000, generator=gen, dtype=torch.float64)
    u = 17.0 + 14.0 * torch.rand(1000, generator=gen, dtype=torch.float64)
    v = 1.0 + 14.0 * torch.rand(1000, generator=gen, dtype=torch.float64)
    p_cam = torch.stack([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z], 1)
    c2w = torch.linalg.inv(scene.w2c)
    scene.means = p_cam @ c2w[:3, :3].T + c2w[:3, 3]
    scene.radii = (0.5 + 2.5 * torch.rand(1000, generator=gen, dtype=torch.float64)) * z / cam.fx
    out = _assert_match(scene, "dense", value_atol=1e-12, grad_rel_atol=1e-10)
    assert float(out.silhouette.detach()[8, 24]) > 0.999  # deep stack really composited


def test_tiny_and_huge_radii_behind_camera_and_borders():
    # sub-pixel sigmas, sigmas bigger than the image, centres off-screen and behind the camera
    tiny = random_test_scene(60, 45, 31, 3, seed=8, sigma_px=(0.02, 0.4), dtype=torch.float64)
    huge = random_test_scene(
        12, 45, 31, 3, seed=9, sigma_px=(20.0, 90.0), opacity=(0.05, 0.4), margin_px=40.0,
        behind=0.3, dtype=torch.float64,
    )  # fmt: skip
    mid = random_test_scene(80, 45, 31, 3, seed=10, margin_px=12.0, behind=0.3, dtype=torch.float64)
    scene = BenchScene(
        *(torch.cat([getattr(s, k) for s in (tiny, huge, mid)]) for k in INPUTS),
        tiny.camera, tiny.w2c,
    )  # fmt: skip
    out = _assert_match(scene, "dense", value_atol=1e-12, grad_rel_atol=1e-10)
    assert not bool(out.visible.all())  # some really are culled
    assert float(out.silhouette.detach().min()) > 0.0  # the huge ones cover every pixel


def test_near_plane_straddling_gaussians():
    scene = random_test_scene(200, 30, 20, 2, seed=11, behind=0.0, dtype=torch.float64)
    c2w = torch.linalg.inv(scene.w2c)
    # put a third of them around the near plane (0.01 m), straddling it
    gen = torch.Generator().manual_seed(12)
    p = scene.means @ scene.w2c[:3, :3].T + scene.w2c[:3, 3]  # camera coordinates
    p[:70, 2] = 0.02 * torch.rand(70, generator=gen, dtype=torch.float64) - 0.005
    scene.means = p @ c2w[:3, :3].T + c2w[:3, 3]
    _assert_match(scene, "dense", value_atol=1e-12, grad_rel_atol=1e-10)


def test_empty_and_fully_culled_scenes():
    cam = Camera(20, 13, 18.0, 18.0, 9.5, 6.0)
    for n in (0, 3):
        means = torch.tensor([[0.0, 0.0, -2.0]] * n).reshape(n, 3).requires_grad_(True)  # behind
        radii = torch.full((n,), 0.1, requires_grad=True)
        rgb = torch.rand(n, 3, requires_grad=True)
        opacity = torch.full((n,), 0.5, requires_grad=True)
        feats = torch.zeros(n, 4, requires_grad=True)
        out = render(means, radii, rgb, opacity, feats, cam, torch.eye(4), backend="native")
        for k in OUTPUTS:
            assert torch.equal(getattr(out, k), torch.zeros_like(getattr(out, k)))
        assert out.features.shape == (13, 20, 4)
        loss = out.rgb.sum() + out.depth.sum() + out.silhouette.sum() + out.features.sum()
        loss.backward()
        if n:
            assert torch.equal(means.grad, torch.zeros_like(means))
            assert torch.equal(rgb.grad, torch.zeros_like(rgb))


def test_features_none_and_float16_inputs():
    scene = random_test_scene(100, 24, 18, 0, seed=13)
    out = render(*scene.inputs()[:4], None, scene.camera, scene.w2c, backend="native")
    ref = render(*scene.inputs()[:4], None, scene.camera, scene.w2c, backend="dense")
    assert out.features.shape == (18, 24, 0)
    torch.testing.assert_close(out.rgb, ref.rgb, rtol=1e-4, atol=2e-6)
    half = render(*(t.half() for t in scene.inputs()[:5]), scene.camera, scene.w2c.half(),
                  backend="native")  # fmt: skip
    assert half.rgb.dtype == torch.float16
    torch.testing.assert_close(half.rgb.float(), ref.rgb, rtol=0, atol=2e-2)


def test_bitwise_deterministic_and_thread_count_independent():
    scene = make_bench_scene(70, 50, 3000, 8, seed=3)
    threads = torch.get_num_threads()
    try:
        runs = []
        for nt in (threads, threads, 1, 3):
            torch.set_num_threads(nt)
            runs.append(_run("native", scene))
    finally:
        torch.set_num_threads(threads)
    for run in runs[1:]:
        _assert_bitwise_equal(run, runs[0])


@pytest.mark.parametrize(
    ("width", "height", "n", "features", "sigma_px", "opacity"),
    [
        (160, 120, 20_000, 16, (0.5, 2.5), (0.2, 1.0)),  # the bench scene's shape
        (45, 29, 3000, 0, (0.3, 12.0), (0.2, 1.0)),  # partial tiles, no features, big radii
        (40, 30, 1500, 19, (0.5, 3.0), (0.02, 0.3)),  # 24 channels (the most in registers)
        (33, 17, 800, 20, (0.5, 4.0), (0.2, 1.0)),  # 25 channels: falls back to AVX2
    ],
)
def test_avx512_paths_are_bitwise_the_avx2_paths(width, height, n, features, sigma_px, opacity):
    if native.simd() != "avx512":
        pytest.skip("this CPU has no AVX-512F (or SGTOOL_NATIVE_AVX512=0)")
    scene = random_test_scene(
        n, width, height, features, seed=n, sigma_px=sigma_px, opacity=opacity
    )
    try:
        assert native.allow_avx512(False) == "avx2"
        avx2 = _run("native", scene)
    finally:
        assert native.allow_avx512(True) == "avx512"
    avx512 = _run("native", scene)
    assert float(avx512[0].silhouette.detach().max()) > 0.5
    _assert_bitwise_equal(avx512, avx2)


def test_bench_row_names_the_kernel_path():
    from sgtool.render.bench_scene import bench_render

    row = bench_render("native", make_bench_scene(32, 24, 300, 4), repeats=1)
    assert row["simd"] == native.simd()
    assert row["simd"] in ("avx512", "avx2", "generic")


def test_matches_reference_on_bench_like_scene():
    scene = make_bench_scene(100, 75, 6000, 16, seed=4)
    _assert_match(scene, "reference", value_atol=2e-6, grad_rel_atol=2e-5)


def test_auto_backend_picks_native_on_cpu():
    assert resolve_backend("auto", "cpu") == "native"


def test_cuda_tensors_are_refused_with_config_error():
    from sgtool.errors import ConfigError

    scene = random_test_scene(5, 8, 8, 1, seed=0)
    meta = [t.to("meta") for t in scene.inputs()[:5]]
    with pytest.raises(ConfigError, match="CPU"):
        native.render_native(*meta, scene.camera, scene.w2c.to("meta"))


def test_build_cli_and_failed_build_warns_once(tmp_path, monkeypatch, caplog, capsys):
    monkeypatch.setenv("SGTOOL_CACHE", str(tmp_path / "cache"))
    assert native.main(["--build"]) == 0
    path = native.library_path()
    assert path.is_file() and str(path).startswith(str(tmp_path))
    assert str(path) in capsys.readouterr().out
    # a compiler that always fails: is_available() is False, with exactly one warning
    monkeypatch.setenv("SGTOOL_CACHE", str(tmp_path / "other"))
    monkeypatch.setenv("CXX", "false")
    monkeypatch.setattr(native, "_state", {"lib": None, "error": None, "warned": False})
    with caplog.at_level(logging.WARNING, logger="sgtool.render.native"):
        assert not native.is_available()
        assert not native.is_available()
    warnings = [r for r in caplog.records if "native renderer unavailable" in r.getMessage()]
    assert len(warnings) == 1
    assert resolve_backend("auto", "cpu") == "reference"
    assert native.main(["--build"]) == 1


def test_build_prunes_only_stale_cache_folders(tmp_path, monkeypatch):
    import os
    import time

    monkeypatch.setenv("SGTOOL_CACHE", str(tmp_path))
    old = tmp_path / "native-0000000000000000"
    recent = tmp_path / "native-1111111111111111"
    for folder in (old, recent):
        folder.mkdir()
        (folder / "libsgtool_rasterize.so").write_bytes(b"x")
    past = time.time() - (native_build.STALE_DAYS + 1) * 86400
    os.utime(old / "libsgtool_rasterize.so", (past, past))
    path = native.build()
    assert path.is_file()
    assert not old.exists()
    assert recent.exists() and path.parent.exists()


def test_gradients_against_finite_differences_float64():
    # an independent check of the kernel's backward, not through another backend
    cam = Camera(13, 11, 14.0, 15.0, 6.3, 4.8)
    gen = torch.Generator().manual_seed(0)
    p_cam = torch.tensor([[0.0, 0.0, 2.0], [0.3, 0.1, 2.6], [-0.4, 0.2, 3.1]], dtype=torch.float64)
    radii = torch.tensor([0.35, 0.3, 0.55], dtype=torch.float64, requires_grad=True)
    rgb = torch.rand(3, 3, dtype=torch.float64, generator=gen, requires_grad=True)
    opacity = torch.tensor([0.5, 0.65, 0.8], dtype=torch.float64, requires_grad=True)
    feats = torch.randn(3, 2, dtype=torch.float64, generator=gen, requires_grad=True)
    q = torch.tensor([math.cos(0.05), math.sin(0.05), 0.0, 0.0], dtype=torch.float64)
    q.requires_grad_(True)
    t = torch.tensor([0.02, -0.01, 0.05], dtype=torch.float64, requires_grad=True)
    means = p_cam.clone().requires_grad_(True)
    wts = torch.randn(11, 13, 7, dtype=torch.float64, generator=gen)

    def f(means, radii, rgb, opacity, feats, q, t):
        out = render(means, radii, rgb, opacity, feats, cam,
                     pose_from_quaternion_translation(q, t), backend="native")  # fmt: skip
        stack = torch.cat(
            [out.rgb, out.features, out.depth[..., None], out.silhouette[..., None]], -1
        )
        return (stack * wts).sum()

    assert torch.autograd.gradcheck(
        f, (means, radii, rgb, opacity, feats, q, t), eps=1e-6, atol=1e-5
    )


@pytest.mark.slow
def test_portable_build_without_openmp_or_avx2(tmp_path, monkeypatch):
    # the fallbacks a compiler without OpenMP / a CPU without AVX2 gets: std::thread workers
    # and the scalar float path; same results as dense, still deterministic
    monkeypatch.setenv("SGTOOL_CACHE", str(tmp_path))
    monkeypatch.setattr(native_build, "OPENMP_FLAGS", ("-fno-such-openmp-flag",))
    monkeypatch.setattr(native_build, "cpu_flags", lambda: ())
    path = native.build()
    lib = native._bind(path)
    assert lib.sg_has_openmp() == 0
    assert lib.sg_simd() == 0  # generic C++: no AVX2, so no AVX-512 path either
    monkeypatch.setattr(native, "_state", {"lib": lib, "error": None, "warned": False})
    scene = random_test_scene(500, 45, 29, 6, seed=14)
    out_a = _assert_match(scene, "dense", value_atol=2e-6, grad_rel_atol=2e-5)
    assert out_a.rgb.shape == (29, 45, 3)
    _assert_bitwise_equal(_run("native", scene), _run("native", scene))
