"""Training-time colour augmentation (models/data.py camera_jitter): off leaves crops and the random stream as they
were; each effect does what it says, measured on small images."""
import cv2
import numpy as np

from posepoison.models.data import PHOTOMETRIC, Augment, camera_jitter


def _image(seed=0, size=64):
    rng = np.random.default_rng(seed)
    base = np.zeros((size, size, 3), np.uint8)
    base[:, : size // 2] = (200, 60, 40)        # a reddish half
    base[:, size // 2:] = (40, 90, 190)         # a bluish half
    return np.clip(base + rng.integers(-20, 21, base.shape), 0, 255).astype(np.uint8)


def test_basic_draws_nothing_and_changes_nothing():
    img = _image()
    rng, ref = np.random.default_rng(3), np.random.default_rng(3)
    out = camera_jitter(img, rng, PHOTOMETRIC["basic"])
    assert np.array_equal(out, img)
    assert rng.random() == ref.random()          # no draws: the basic samples are unchanged


def test_each_effect_is_measurable():
    img = _image()
    hue = camera_jitter(img, np.random.default_rng(3), Augment(hue_deg=30.0))
    drawn_deg = np.random.default_rng(3).uniform(-30.0, 30.0)     # the shift camera_jitter draws first
    dh = np.abs(cv2.cvtColor(hue, cv2.COLOR_RGB2HSV)[..., 0].astype(int)
                - cv2.cvtColor(img, cv2.COLOR_RGB2HSV)[..., 0].astype(int))
    dh = np.minimum(dh, 180 - dh)                # hue is circular, 2 degrees per level
    assert abs(np.median(dh) - abs(drawn_deg) / 2) <= 1.0   # shifted by the drawn angle (+ rounding)
    grey = camera_jitter(img, np.random.default_rng(1), Augment(gray_prob=1.0))
    assert np.array_equal(grey[..., 0], grey[..., 1]) and np.array_equal(grey[..., 1], grey[..., 2])
    blur = camera_jitter(img, np.random.default_rng(1), Augment(blur_prob=1.0, blur_sigma_px=2.0))
    sharp = lambda x: cv2.Laplacian(x[..., 1].astype(np.float32), cv2.CV_32F).var()
    assert sharp(blur) < 0.5 * sharp(img)
    flat = np.full((64, 64, 3), 128, np.uint8)
    noisy = camera_jitter(flat, np.random.default_rng(1), Augment(noise_std=8.0))
    assert 0.5 < noisy.astype(np.float32).std() < 8.5


def test_camera_preset_is_deterministic_per_stream():
    img = _image()
    a = camera_jitter(img, np.random.default_rng([0, 2, 5]), PHOTOMETRIC["camera"])
    b = camera_jitter(img, np.random.default_rng([0, 2, 5]), PHOTOMETRIC["camera"])
    assert a.shape == img.shape and a.dtype == np.uint8 and np.array_equal(a, b)
    assert not np.array_equal(a, img)
