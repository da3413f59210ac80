"""What a training item does to its image and points before the network sees them: the
input normalisation (also evaluation's), point jitter, photometric augmentation, resizing
and cropping with the intrinsics and labels moved alike. Pure functions of arrays and a
numpy Generator."""

from __future__ import annotations

import numpy as np

from p2data.errors import InputError
from p2data.geometry.camera import in_image, project_points
from p2data.geometry.transforms import invert_rigid, transform_points
from p2net.data.config import IMAGE_NORMS

#: ImageNet statistics (the ``imagenet`` image normalisation).
MEAN_RGB = np.array([0.485, 0.456, 0.406], np.float32)
STD_RGB = np.array([0.229, 0.224, 0.225], np.float32)


def normalise_image(img: np.ndarray, mode: str) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1] -> the network input, (3, H, W) float32.

    ``imagenet``: minus the ImageNet mean, over its std, per channel (fixed statistics:
    a sensor's gain, exposure and white balance stay in the input). ``per-image``: minus
    the image's own mean, over its own std, per channel, as the official loader's
    ``online_img_trans`` computes it on the 0-255 image: (x - mean) / (std + 1e-5) in 0-255
    units, i.e. 1e-5 / 255 added to the std of this [0, 1] image (in training and
    evaluation).
    """
    if mode == "imagenet":
        out = (img - MEAN_RGB) / STD_RGB
    elif mode == "per-image":
        x = img.astype(np.float64) * 255.0
        mean = x.mean(axis=(0, 1))
        out = (x - mean) / (x.std(axis=(0, 1)) + 1e-5)
    else:
        raise ValueError(f"image normalisation must be one of {', '.join(IMAGE_NORMS)}, "
                         f"got {mode!r}")
    return np.ascontiguousarray(out.transpose(2, 0, 1), dtype=np.float32)


def jitter_points(kind: str, size_m: float, shape: tuple, rng: np.random.Generator) -> np.ndarray:
    """(shape) float32 point offsets: N(0, size^2) or U[0, size) per axis."""
    if kind == "gaussian":
        return rng.normal(0, size_m, shape).astype(np.float32)
    return (rng.random(shape) * size_m).astype(np.float32)


def photometric_jitter(img: np.ndarray, s: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1] -> the same image with brightness, contrast and
    saturation scaled by factors from [1 - s, 1 + s] and a Gaussian blur of sigma from
    [0, 2 s] px; values clipped to [0, 1]. Geometry (and so every label) is unchanged."""
    import cv2

    b, c, sat = rng.uniform(1 - s, 1 + s, size=3)
    sigma = rng.uniform(0, 2 * s)
    out = img * np.float32(b)
    mean = np.float32(out.mean(dtype=np.float64))  # float32 scalar: no float64 temporaries
    out = (out - mean) * np.float32(c) + mean
    grey = out @ np.array([0.299, 0.587, 0.114], np.float32)
    out = (out - grey[..., None]) * np.float32(sat) + grey[..., None]
    if sigma > 0.05:  # below that a 3x3 kernel is the identity to float precision
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=float(sigma))
    return np.clip(out, 0, 1).astype(np.float32)


def in_view(points, T_world_camera, T_world_fragment, K, hw) -> np.ndarray:
    """(N,) bool: fragment points in front of the camera that project inside an (H, W)
    image."""
    cam = transform_points(invert_rigid(T_world_camera) @ T_world_fragment, points)
    uv, z = project_points(cam, K)
    return in_image(uv, z, *hw)


def resize_item(image, depth, K, pixel, scale):
    """(image, depth, K, pixels) at ``scale`` (pixel centres at integers: the labels'
    (N, 2) (u, v) and K move with the image)."""
    import cv2

    h, w = image.shape[:2]
    nh, nw = round(h * scale), round(w * scale)
    sx, sy = nw / w, nh / h
    image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    depth = cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST)
    S = np.diag([sx, sy, 1.0])
    # Pixel centres at integers: u' = (u + 0.5) * s - 0.5.
    K = S @ K
    K[0, 2] += 0.5 * sx - 0.5
    K[1, 2] += 0.5 * sy - 0.5
    pixel = (pixel + 0.5) * [sx, sy] - 0.5
    return image, depth, K, pixel


def random_crop(image, depth, K, pixel, size, rng):
    """A ``size`` square crop near a random correspondence: (image, depth, K, pixels inside
    it, their (N,) bool mask)."""
    h, w = image.shape[:2]
    if size > min(h, w):
        raise InputError(f"crop of {size} px is larger than the image ({w}x{h})")
    # Centre the crop on a random correspondence, so most crops hold labels.
    if len(pixel):
        cu, cv = pixel[rng.integers(len(pixel))]
        x0 = int(np.clip(round(cu - size / 2 + rng.uniform(-size / 4, size / 4)), 0, w - size))
        y0 = int(np.clip(round(cv - size / 2 + rng.uniform(-size / 4, size / 4)), 0, h - size))
    else:
        x0, y0 = int(rng.integers(0, w - size + 1)), int(rng.integers(0, h - size + 1))
    image = image[y0:y0 + size, x0:x0 + size]
    depth = depth[y0:y0 + size, x0:x0 + size]
    K = K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    pixel = pixel - [x0, y0]
    keep = (pixel[:, 0] >= 0) & (pixel[:, 0] <= size - 1) & (pixel[:, 1] >= 0) & (
        pixel[:, 1] <= size - 1)
    return image, depth, K, pixel[keep], keep
