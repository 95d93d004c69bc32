"""Image metrics against independent implementations (scikit-image, torchmetrics, scipy,
pytorch_msssim) on real TUM frames."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from sgtool.metrics.image import (
    LpipsAlex,
    depth_l1_cm,
    load_lpips,
    lpips,
    ms_ssim,
    ms_ssim_levels,
    psnr,
    ssim,
    ssim_map,
)


def _rgb(path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


@pytest.fixture
def frames(tum_fr1_xyz):
    """(gt, render-like) pair: frame 0 and a blend of it with a blurred frame 1, plus noise."""
    files = sorted((tum_fr1_xyz / "rgb").glob("*.png"))
    gt = _rgb(files[0])
    other = cv2.GaussianBlur(_rgb(files[1]), (5, 5), 1.0)
    rng = np.random.default_rng(0)
    pred = 0.5 * gt + 0.45 * other + rng.normal(0, 0.02, other.shape)
    pred = np.clip(pred, 0, 1).astype(np.float32)
    return pred, gt


def test_psnr_matches_skimage_and_torchmetrics(frames):
    from skimage.metrics import peak_signal_noise_ratio
    from torchmetrics.functional.image import peak_signal_noise_ratio as tm_psnr

    pred, gt = frames
    ours = psnr(pred, gt)
    sk = peak_signal_noise_ratio(gt.astype(np.float64), pred.astype(np.float64), data_range=1.0)
    tm = float(
        tm_psnr(torch.from_numpy(pred).double(), torch.from_numpy(gt).double(), data_range=1.0)
    )
    assert ours == pytest.approx(sk, abs=1e-4)
    assert ours == pytest.approx(tm, abs=1e-4)
    assert 15.0 < ours < 40.0
    # torch input gives the same number; identical images give inf
    assert psnr(torch.from_numpy(pred), torch.from_numpy(gt)) == pytest.approx(ours, abs=1e-9)
    assert psnr(gt, gt) == math.inf


def test_psnr_mask_equals_psnr_of_selected_pixels(frames):
    pred, gt = frames
    mask = np.zeros(gt.shape[:2], bool)
    mask[100:300, 50:400] = True
    expected = 10 * math.log10(1.0 / np.mean((pred[mask].astype(np.float64) - gt[mask]) ** 2))
    assert psnr(pred, gt, mask=mask) == pytest.approx(expected, abs=1e-9)
    with pytest.raises(ValueError, match="no pixels"):
        psnr(pred, gt, mask=np.zeros_like(mask))


def test_ssim_matches_skimage(frames):
    from skimage.metrics import structural_similarity

    pred, gt = frames
    kw = dict(gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0)
    sk = structural_similarity(gt.astype(np.float64), pred.astype(np.float64), channel_axis=2, **kw)
    assert ssim(pred, gt) == pytest.approx(sk, abs=1e-4)
    assert 0.2 < sk < 0.99
    # grey images and the masked variant against skimage's full SSIM map
    g0, g1 = gt[..., 1].astype(np.float64), pred[..., 1].astype(np.float64)
    sk_g, full = structural_similarity(g0, g1, full=True, **kw)
    assert ssim(g1, g0) == pytest.approx(sk_g, abs=1e-4)
    mask = np.zeros(g0.shape, bool)
    mask[:240] = True
    inner = full[5:-5, 5:-5][mask[5:-5, 5:-5]]
    assert ssim(g1, g0, mask=mask) == pytest.approx(inner.mean(), abs=1e-4)


def _ms_ssim_scipy(x: np.ndarray, y: np.ndarray) -> float:
    """Independent MS-SSIM (Wang 2003, pytorch_msssim conventions) with scipy filters."""
    from scipy.ndimage import gaussian_filter

    weights = np.array([0.0448, 0.2856, 0.3001, 0.2363, 0.1333])
    c1, c2 = 0.01**2, 0.03**2

    def stats(a, b):
        f = lambda z: gaussian_filter(z, 1.5, truncate=3.5, mode="constant")[5:-5, 5:-5]  # noqa: E731
        ma, mb = f(a), f(b)
        cs = (2 * (f(a * b) - ma * mb) + c2) / (f(a * a) - ma**2 + f(b * b) - mb**2 + c2)
        lum = (2 * ma * mb + c1) / (ma**2 + mb**2 + c1)
        return (lum * cs).mean(), cs.mean()

    def down(a):
        ph, pw = a.shape[0] % 2, a.shape[1] % 2
        a = np.pad(a, ((ph, ph), (pw, pw)))
        h, w = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
        return a[:h, :w].reshape(h // 2, 2, w // 2, 2).mean((1, 3))

    vals = []
    for ch in range(x.shape[2]):
        a, b = x[..., ch].astype(np.float64), y[..., ch].astype(np.float64)
        terms = []
        for level in range(5):
            s, cs = stats(a, b)
            terms.append(max(cs, 0.0) if level < 4 else max(s, 0.0))
            a, b = down(a), down(b)
        vals.append(np.prod(np.array(terms) ** weights))
    return float(np.mean(vals))


def test_ms_ssim_matches_scipy_reference(frames):
    pred, gt = frames[0][:200, :260], frames[1][:200, :260]
    ref = _ms_ssim_scipy(pred, gt)
    assert ms_ssim(pred, gt) == pytest.approx(ref, abs=1e-4)
    assert 0.3 < ref < 0.999


def test_ms_ssim_matches_pytorch_msssim(frames):
    """The authors' evaluation calls pytorch_msssim.ms_ssim(data_range=1) and calls it SSIM."""
    pm = pytest.importorskip("pytorch_msssim")
    pred, gt = frames
    for crop in ((176, 240), (175, 233)):  # even and odd sizes (odd ones are padded when pooled)
        p, g = pred[: crop[0], : crop[1]], gt[: crop[0], : crop[1]]
        tp = torch.from_numpy(p).permute(2, 0, 1)[None].double()
        tg = torch.from_numpy(g).permute(2, 0, 1)[None].double()
        ref = float(pm.ms_ssim(tp, tg, data_range=1.0))
        assert ms_ssim(p, g) == pytest.approx(ref, abs=1e-4)


def test_ms_ssim_small_images_use_fewer_scales(frames, caplog):
    pred, gt = frames
    assert ms_ssim_levels(480, 640) == 5
    assert ms_ssim_levels(161, 200) == 5
    assert ms_ssim_levels(160, 200) == 4
    assert ms_ssim_levels(20, 30) == 1
    assert ms_ssim_levels(10, 30) == 0
    small_p, small_g = pred[:20, :30], gt[:20, :30]
    from sgtool.metrics import image

    image._WARNED_SIZES.discard((20, 30))
    with caplog.at_level("DEBUG"):
        v = ms_ssim(small_p, small_g)
    # issue 31: a debug line, not a warning at every eval (the report says it once)
    assert [r.levelname for r in caplog.records if "1 of 5 scales" in r.message] == ["DEBUG"]
    assert v == pytest.approx(max(ssim(small_p, small_g), 0.0), abs=1e-9)  # one scale = SSIM
    with pytest.raises(ValueError, match="at least 11"):
        ms_ssim(pred[:10, :30], gt[:10, :30])


def test_ssim_map_is_differentiable_and_same_padding_keeps_size():
    torch.manual_seed(0)
    a = torch.rand(7, 8, 1, dtype=torch.float64, requires_grad=True)
    b = torch.rand(7, 8, 1, dtype=torch.float64)
    for padding in ("valid", "same"):
        assert torch.autograd.gradcheck(
            lambda x, p=padding: ssim_map(x, b, padding=p, window=5, sigma=1.0).mean(), (a,)
        )
    # the default 11-tap window: autograd vs a central difference along a random direction
    x = torch.rand(16, 17, 3, dtype=torch.float64, requires_grad=True)
    y = torch.rand(16, 17, 3, dtype=torch.float64)
    v = torch.randn_like(x)
    ssim_map(x, y, padding="same").mean().backward()
    eps = 1e-6
    with torch.no_grad():
        fd = (
            ssim_map(x + eps * v, y, padding="same").mean()
            - ssim_map(x - eps * v, y, padding="same").mean()
        )
    assert float((x.grad * v).sum()) == pytest.approx(float(fd) / (2 * eps), rel=1e-6)
    assert ssim_map(x, y).shape == (6, 7, 3)
    assert ssim_map(x, y, padding="same").shape == (16, 17, 3)
    assert float(ssim_map(y, y).mean()) == pytest.approx(1.0, abs=1e-12)
    assert ssim_map(x.detach().float(), y.float()).dtype == torch.float32
    with pytest.raises(ValueError, match="same shape"):
        ssim_map(x, y[:12])


def test_depth_l1_over_valid_gt_pixels():
    gt = np.array([[1.0, 2.0], [0.0, 4.0]], np.float32)
    pred = np.array([[1.1, 1.5], [9.0, 4.0]], np.float32)
    # valid gt: 3 pixels, errors 0.1, 0.5, 0.0 m -> mean 0.2 m = 20 cm
    assert depth_l1_cm(pred, gt) == pytest.approx(20.0, abs=1e-4)
    assert depth_l1_cm(pred, gt, mask=np.array([[True, False], [True, True]])) == pytest.approx(
        5.0, abs=1e-4
    )
    assert math.isnan(depth_l1_cm(pred, np.zeros_like(gt)))


def test_lpips_code_path_with_random_weights(frames, tmp_path, lpips_state):
    pred, gt = frames
    pred, gt = pred[:128, :160], gt[:128, :160]
    path = tmp_path / "alex.pth"
    state = lpips_state()
    torch.save(state, path)
    model = load_lpips(path)
    assert lpips(gt, gt, model) == pytest.approx(0.0, abs=1e-7)
    d = lpips(pred, gt, model)
    assert d > 1e-3 and d == pytest.approx(lpips(gt, pred, model), rel=1e-5)
    # independent check of layer 1 alone: zero the other heads, compute by hand
    for i in range(1, 5):
        state[f"lin{i}.model.1.weight"] = torch.zeros_like(state[f"lin{i}.model.1.weight"])
    one = LpipsAlex(state)
    shift = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)

    def feat(img):
        x = (torch.from_numpy(img).permute(2, 0, 1)[None] * 2 - 1 - shift) / scale
        w, bias = state["net.slice1.0.weight"], state["net.slice1.0.bias"]
        f = torch.relu(torch.nn.functional.conv2d(x, w, bias, stride=4, padding=2))
        return f / (f.norm(dim=1, keepdim=True) + 1e-10)

    diff = (feat(pred) - feat(gt)) ** 2
    expected = float((diff * state["lin0.model.1.weight"]).sum(1).mean())
    assert lpips(pred, gt, one) == pytest.approx(expected, rel=1e-4)


def test_lpips_bad_weights_are_user_errors(tmp_path):
    from sgtool.errors import ConfigError

    with pytest.raises(ConfigError, match="not found"):
        load_lpips(tmp_path / "missing.pth")
    bad = tmp_path / "bad.pth"
    torch.save({"foo": torch.zeros(1)}, bad)
    with pytest.raises(ConfigError, match="not an AlexNet-LPIPS state dict"):
        load_lpips(bad)
