"""Camera images to network input: JPEG/PNG decode (or a raw pixel buffer), resize + crop to the network
size, and the matching intrinsics. The one implementation: the dataset reader (files), gem_node
(:mod:`gem_ros.conversions`: messages) and gem-bag-infer (:mod:`bags.messages`) all call it.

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

from gem_core.ingest.errors import InputRejected, RejectReason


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


def _reduced_decode_mode(tf: ResizeCrop) -> tuple[int, int]:
    """(cv2 imread flag, reduction factor): libjpeg's 1/8, 1/4 or 1/2 decode when it still covers the target."""
    for f, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if tf.scale * f <= 1.0:
            return flag, f
    return cv2.IMREAD_COLOR, 1


def resize_crop(image: np.ndarray, tf: ResizeCrop) -> np.ndarray:
    """Scale an image to ``tf.scaled_size`` and crop it to ``tf.out_size`` (any channel order: per channel).

    Args:
        image: [h, w, C] uint8 (the source, or the source already reduced by the JPEG decoder).
        tf: the transform (:func:`resize_crop_for` of the source size).

    Returns:
        [H, W, C] uint8, contiguous.
    """
    sh, sw = tf.scaled_size
    dh, dw = image.shape[:2]
    if (dh, dw) != (sh, sw):
        interp = cv2.INTER_AREA if sh < dh else cv2.INTER_LINEAR
        image = cv2.resize(image, (sw, sh), interpolation=interp)
    out_h, out_w = tf.out_size
    return np.ascontiguousarray(image[tf.top:tf.top + out_h, tf.left:tf.left + out_w])


def decode_network_image(encoded: np.ndarray, src_size: tuple[int, int], cfg: ImageConfig
                         ) -> tuple[np.ndarray, ResizeCrop]:
    """Decode a JPEG/PNG byte buffer, resize and crop it to the network input: THE image path of the dataset
    reader, the node and gem-bag-infer (the same pixels for the same bytes).

    Decodes at 1/2, 1/4 or 1/8 size directly (libjpeg) when that still covers the target.

    Args:
        encoded: [L] uint8, the file or message bytes.
        src_size: (h, w) pixels the source is announced as (sample_data, CameraInfo).
        cfg: output size and crop.

    Returns:
        (RGB image [H, W, 3] uint8, the transform applied; its ``adjust_intrinsics`` maps K).

    Raises:
        InputRejected: UNDECODABLE_IMAGE, or BAD_SIZE when the decoded size disagrees with ``src_size``.
    """
    tf = resize_crop_for(src_size, cfg)
    mode, factor = _reduced_decode_mode(tf)
    raw = np.asarray(encoded, dtype=np.uint8).reshape(-1)
    bgr = cv2.imdecode(raw, mode) if raw.size else None
    if bgr is None:
        raise InputRejected(RejectReason.UNDECODABLE_IMAGE, f"{raw.size} bytes do not decode (corrupt or not an image)")
    h, w = src_size
    dh, dw = bgr.shape[:2]
    if abs(dh * factor - h) >= factor or abs(dw * factor - w) >= factor:
        raise InputRejected(RejectReason.BAD_SIZE, f"image is {dw * factor}x{dh * factor} but its source size is "
                                                   f"announced as {w}x{h}")
    return cv2.cvtColor(resize_crop(bgr, tf), cv2.COLOR_BGR2RGB), tf


RAW_ENCODINGS: dict[str, tuple[int, int | None]] = {  # encoding: (channels, cv2 conversion to RGB)
    "rgb8": (3, None), "bgr8": (3, cv2.COLOR_BGR2RGB), "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB), "mono8": (1, cv2.COLOR_GRAY2RGB),
}
"""The uncompressed pixel encodings :func:`raw_network_image` takes (ROS ``sensor_msgs/Image`` names)."""


def raw_network_image(data: bytes | np.ndarray, height: int, width: int, step: int, encoding: str,
                      src_size: tuple[int, int], cfg: ImageConfig) -> tuple[np.ndarray, ResizeCrop]:
    """An uncompressed pixel buffer (rows of ``step`` bytes) resized and cropped to the network input.

    Args:
        data: the buffer, at least ``step * height`` bytes.
        height, width, step: rows, columns, bytes per row of the buffer.
        encoding: one of :data:`RAW_ENCODINGS`.
        src_size: (h, w) the camera's CameraInfo announces; must equal (height, width).
        cfg: output size and crop.

    Returns / raises as :func:`decode_network_image` (BAD_ENCODING for other encodings, BAD_SIZE when the
    buffer or the size disagree).
    """
    if encoding not in RAW_ENCODINGS:
        raise InputRejected(RejectReason.BAD_ENCODING,
                            f"Image encoding {encoding!r} is not one of {', '.join(RAW_ENCODINGS)}")
    channels, conversion = RAW_ENCODINGS[encoding]
    h, w, step = int(height), int(width), int(step)
    if (h, w) != tuple(src_size):
        raise InputRejected(RejectReason.BAD_SIZE, f"image is {w}x{h} but its CameraInfo says {src_size[1]}x{src_size[0]}")
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else \
        np.asarray(data, dtype=np.uint8).reshape(-1)
    if h == 0 or w == 0 or step < w * channels or len(buf) < step * h:
        raise InputRejected(RejectReason.BAD_SIZE, f"Image {w}x{h} {encoding} step {step} holds "
                                                   f"{len(buf)} bytes (needs {max(step, w * channels) * h})")
    img = np.ascontiguousarray(buf[: step * h].reshape(h, step)[:, : w * channels].reshape(h, w, channels))
    if conversion is not None:
        img = cv2.cvtColor(img, conversion)
    tf = resize_crop_for(src_size, cfg)
    return resize_crop(img, tf), tf


def load_image(path: str | Path, src_size: tuple[int, int], cfg: ImageConfig) -> tuple[np.ndarray, ResizeCrop]:
    """Decode, resize and crop one image file (:func:`decode_network_image`).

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
    try:
        return decode_network_image(raw, src_size, cfg)
    except InputRejected as exc:
        if exc.reason is RejectReason.BAD_SIZE:
            raise ValueError(f"camera image {path}: {exc.detail} (sample_data)") from None
        raise ValueError(f"camera image {path} cannot be decoded (corrupt or not an image)") from None


__all__ = ["ImageConfig", "ResizeCrop", "resize_crop_for", "resize_crop", "decode_network_image", "RAW_ENCODINGS",
           "raw_network_image", "load_image"]
