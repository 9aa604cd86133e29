"""Camera image loading: JPEG decode, resize + crop to the network size, and the matching intrinsics.

The transform is "scale to cover, then crop": the image is scaled by s = max(H / h, W / w) (aspect kept)
and cropped to (H, W), horizontally centred and vertically from the bottom (the sky is dropped first) or
centred. The camera matrix follows: fx, fy, cx, cy scale by s, then cx -= left, cy -= top.
JPEGs are decoded at 1/2, 1/4 or 1/8 size by libjpeg directly when that is still at least the target
size (much faster for 1600x900 sources).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


@dataclass(frozen=True)
class ImageConfig:
    """Network input images.

    Attributes:
        image_size: (H, W) pixels of the output images.
        crop_bottom: keep the bottom rows when cropping vertically (True) or crop centred (False).
    """

    image_size: tuple[int, int] = (256, 704)
    crop_bottom: bool = True

    def __post_init__(self) -> None:
        h, w = self.image_size
        if h <= 0 or w <= 0:
            raise ValueError(f"image_size must be positive (H, W), got {self.image_size}")


@dataclass(frozen=True)
class ResizeCrop:
    """The geometric transform from a source image (h, w) to the output (H, W)."""

    scale: float
    scaled_size: tuple[int, int]  # (h', w') after scaling
    left: int
    top: int
    out_size: tuple[int, int]     # (H, W)

    def adjust_intrinsics(self, k: np.ndarray) -> np.ndarray:
        """[3, 3] camera matrix of the source image -> the one of the output image."""
        out = np.asarray(k, dtype=np.float64).copy()
        out[:2, :] *= self.scale
        out[0, 2] -= self.left
        out[1, 2] -= self.top
        return out


def resize_crop_for(src_size: tuple[int, int], cfg: ImageConfig) -> ResizeCrop:
    """The transform taking an (h, w) source to ``cfg.image_size``."""
    h, w = src_size
    out_h, out_w = cfg.image_size
    scale = max(out_h / h, out_w / w)
    sh, sw = max(out_h, int(round(h * scale))), max(out_w, int(round(w * scale)))
    left = (sw - out_w) // 2
    top = sh - out_h if cfg.crop_bottom else (sh - out_h) // 2
    return ResizeCrop(scale=scale, scaled_size=(sh, sw), left=left, top=top, out_size=(out_h, out_w))


def load_image(path: str | Path, src_size: tuple[int, int], cfg: ImageConfig) -> tuple[np.ndarray, ResizeCrop]:
    """Decode, resize and crop one image.

    Args:
        path: JPEG/PNG file.
        src_size: (h, w) of the stored image as recorded in sample_data (height, width).
        cfg: output size and crop.

    Returns:
        (image [H, W, 3] uint8 RGB, the transform applied).

    Raises:
        FileNotFoundError: missing file. ValueError: undecodable file or a size that disagrees with
        ``src_size``; both name the file.
    """
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise FileNotFoundError(f"camera image {path} does not exist") from None
    tf = resize_crop_for(src_size, cfg)
    factor = 1
    for f, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if tf.scale * f <= 1.0:
            factor, mode = f, flag
            break
    else:
        mode = cv2.IMREAD_COLOR
    bgr = cv2.imdecode(raw, mode) if raw.size else None
    if bgr is None:
        raise ValueError(f"camera image {path} cannot be decoded (corrupt or not an image)")
    h, w = src_size
    dh, dw = bgr.shape[:2]
    if abs(dh * factor - h) >= factor or abs(dw * factor - w) >= factor:
        raise ValueError(f"camera image {path} is {dw * factor}x{dh * factor}, but sample_data says {w}x{h}")
    sh, sw = tf.scaled_size
    if (dh, dw) != (sh, sw):
        interp = cv2.INTER_AREA if sh < dh else cv2.INTER_LINEAR
        bgr = cv2.resize(bgr, (sw, sh), interpolation=interp)
    out_h, out_w = tf.out_size
    bgr = bgr[tf.top:tf.top + out_h, tf.left:tf.left + out_w]
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), tf


__all__ = ["ImageConfig", "ResizeCrop", "resize_crop_for", "load_image"]
