"""Tests for sfmcli.features: image loading errors, resizing, SIFT/RootSIFT extraction, npz cache."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sfmcli.errors import InputError
from sfmcli.features import Features, extract_sift, feature_cache_key, load_image


def textured_image(seed: int = 0, size: tuple[int, int] = (320, 240)) -> np.ndarray:
    """A (H,W) uint8 image with blurred noise and random rectangles (plenty of SIFT corners)."""
    rng = np.random.default_rng(seed)
    w, h = size
    img = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2.0)
    for _ in range(40):
        x, y = rng.integers(0, w - 20), rng.integers(0, h - 20)
        cv2.rectangle(img, (int(x), int(y)), (int(x + rng.integers(5, 30)), int(y + rng.integers(5, 30))),
                      float(rng.uniform(0, 255)), -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_load_image_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_image(tmp_path / "missing.png")
    with pytest.raises(InputError, match="folder"):
        load_image(tmp_path)
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        load_image(tmp_path / "empty.png")
    (tmp_path / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really a png" * 10)
    with pytest.raises(InputError, match="corrupt"):
        load_image(tmp_path / "corrupt.png")
    with pytest.raises(InputError) as info:
        load_image(tmp_path / "missing.png")
    assert "\n" not in str(info.value) and "missing.png" in str(info.value)


def test_load_image_resize_and_color(tmp_path):
    img = textured_image(size=(400, 200))
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), img)
    full = load_image(path)
    assert full.image.shape == (200, 400) and full.scale == 1.0 and full.original_size == (400, 200)
    small = load_image(path, max_size=100)
    assert small.image.shape == (50, 100) and small.scale == pytest.approx(0.25)
    assert small.original_size == (400, 200)
    color = load_image(path, max_size=1000, grayscale=False)
    assert color.image.shape == (200, 400, 3) and color.scale == 1.0


def test_extract_sift_sorted_and_normalised():
    img = textured_image()
    feats = extract_sift(img, max_keypoints=150, keep="response")
    assert 50 < len(feats) <= 150
    assert feats.keypoints.shape == (len(feats), 2) and feats.keypoints.dtype == np.float32
    assert feats.descriptors.shape == (len(feats), 128) and feats.descriptors.dtype == np.float32
    assert np.all(np.diff(feats.scores) <= 0)
    np.testing.assert_allclose(np.linalg.norm(feats.descriptors, axis=1), 1.0, atol=1e-5)
    assert feats.image_size == (320, 240)
    allf = extract_sift(img, max_keypoints=0)
    assert len(allf) >= len(feats)
    # the kept keypoints are the strongest of the full set
    assert feats.scores.min() >= np.sort(allf.scores)[::-1][len(feats) - 1] - 1e-6
    root = extract_sift(img, max_keypoints=150, rootsift=True, keep="response")
    assert np.all(root.descriptors >= 0)
    np.testing.assert_allclose(np.linalg.norm(root.descriptors, axis=1), 1.0, atol=1e-5)


def test_extract_sift_keep_scale_and_contrast():
    """keep="scale" (the default) keeps the largest keypoints of the full set (sorted by size, described like
    the rest), and a lower contrast threshold finds more keypoints."""
    img = textured_image(1)
    allf = extract_sift(img, max_keypoints=0)
    large = extract_sift(img, max_keypoints=60)  # the default
    assert len(large) == 60 and np.all(np.diff(large.sizes) <= 0)
    assert large.sizes.min() >= np.sort(allf.sizes)[::-1][59] - 1e-4
    np.testing.assert_allclose(np.linalg.norm(large.descriptors, axis=1), 1.0, atol=1e-5)
    same = {tuple(p) for p in np.round(allf.keypoints, 3)}
    assert all(tuple(p) in same for p in np.round(large.keypoints, 3))
    assert len(extract_sift(img, max_keypoints=0, contrast=0.02)) > len(allf)
    with pytest.raises(ValueError, match="keep"):
        extract_sift(img, keep="biggest")


def test_sift_on_a_large_image_runs_on_a_downscaled_copy_with_full_size_coordinates():
    """Above max_size SIFT detects on the cv2.resize copy; keypoints come back in the input's pixels (centres
    at integers), so they are the small image's detections mapped by each axis' own ratio."""
    big = textured_image(3, (661, 500))  # 661 -> 300 rounds the height to 227: unequal axis ratios
    small = cv2.resize(big, (300, 227), interpolation=cv2.INTER_AREA)
    capped, ref = extract_sift(big, 300, max_size=300), extract_sift(small, 300, max_size=None)
    assert capped.image_size == (661, 500) and len(capped) == len(ref) > 50
    ratio = np.array([300 / 661, 227 / 500])
    np.testing.assert_allclose(capped.keypoints, (ref.keypoints + 0.5) / ratio - 0.5, atol=1e-3)
    np.testing.assert_allclose(capped.descriptors, ref.descriptors)
    np.testing.assert_allclose(capped.sizes, ref.sizes / ratio.mean(), rtol=1e-5)
    full = extract_sift(big, 300, max_size=None)
    assert full.image_size == (661, 500) and not np.allclose(full.keypoints[:10], capped.keypoints[:10])
    same = extract_sift(big, 300, max_size=661)  # at the limit: untouched
    np.testing.assert_array_equal(same.keypoints, full.keypoints)


def test_extract_sift_blank_image():
    feats = extract_sift(np.full((64, 64), 128, np.uint8))
    assert len(feats) == 0 and feats.descriptors.shape == (0, 128)


def test_features_save_load_and_cache_key(tmp_path):
    feats = extract_sift(textured_image(1), max_keypoints=100)
    feats.save(tmp_path / "f.npz")
    back = Features.load(tmp_path / "f.npz")
    np.testing.assert_array_equal(back.keypoints, feats.keypoints)
    np.testing.assert_array_equal(back.descriptors, feats.descriptors)
    assert back.image_size == feats.image_size
    (tmp_path / "bad.npz").write_bytes(b"junk")
    with pytest.raises(InputError, match="bad.npz"):
        Features.load(tmp_path / "bad.npz")
    with pytest.raises(InputError, match="not found"):
        Features.load(tmp_path / "none.npz")
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), textured_image())
    k1 = feature_cache_key(img, {"max_keypoints": 2000})
    assert k1 == feature_cache_key(img, {"max_keypoints": 2000})
    assert k1 != feature_cache_key(img, {"max_keypoints": 1000})
    copy = tmp_path / "copy.png"  # same bytes elsewhere: same key; new bytes: a new key
    copy.write_bytes(img.read_bytes())
    assert feature_cache_key(copy, {"max_keypoints": 2000}) == k1
    cv2.imwrite(str(copy), 255 - textured_image())
    assert feature_cache_key(copy, {"max_keypoints": 2000}) != k1
