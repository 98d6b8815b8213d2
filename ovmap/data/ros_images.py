"""Pixels of ROS image messages (``sensor_msgs/Image`` and ``sensor_msgs/CompressedImage``, as
``rosbags`` deserialises them) as the arrays ``ovmap`` frames hold.

Colour: ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8`` (grey repeated into 3 channels), or a
JPEG / PNG ``CompressedImage``. Depth: ``16UC1`` / ``mono16`` (value / ``depth_scale`` metres),
``32FC1`` (metres; NaN, inf and negatives become 0 = invalid), or a ``CompressedImage`` from
``compressed_depth_image_transport`` (``"16UC1; compressedDepth png"``, and ``"32FC1;
compressedDepth png"``, whose PNG holds quantised inverse depth) or a plain 16-bit PNG. Anything
else is an ``InputError`` naming the bag, the topic and the encoding.
"""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from ovmap.errors import InputError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE, COMPRESSED)

COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_DEPTH_HEADER = 12  # compressed_depth_image_transport's ConfigHeader: int32 format, float32 × 2


def _fail(bag: Path, topic: str, message: str) -> InputError:
    return InputError(f"topic {topic}: {message}", path=bag)


def _unsupported_colour(bag: Path, topic: str, encoding: str) -> InputError:
    return _fail(
        bag,
        topic,
        f"colour encoding {encoding!r} is not supported; colour must be a sensor_msgs/Image "
        f"in {', '.join(COLOR_ENCODINGS)} or a JPEG/PNG sensor_msgs/CompressedImage",
    )


def _unsupported_depth(bag: Path, topic: str, encoding: str) -> InputError:
    return _fail(
        bag,
        topic,
        f"depth encoding {encoding!r} is not supported; depth must be a sensor_msgs/Image in "
        f"{', '.join(DEPTH_ENCODINGS)} (16-bit values are divided by depth_scale, 32FC1 is "
        "metres) or a compressedDepth / 16-bit PNG sensor_msgs/CompressedImage",
    )


def _raw_pixels(msg, channels: int, dtype: str, bag: Path, topic: str) -> np.ndarray:
    """(H, W, channels) array of a raw ``Image`` whose pixels are ``channels`` × ``dtype``;
    honours ``step`` (row padding) and ``is_bigendian``."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = w * channels * dt.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if h < 1 or w < 1 or step < row or data.size < h * step:
        raise _fail(
            bag,
            topic,
            f"{msg.encoding} image of {w}×{h} (W×H) with step {step} needs {h * max(step, row)} "
            f"bytes; the message holds {data.size}",
        )
    rows = np.ascontiguousarray(data[: h * step].reshape(h, step)[:, :row])
    return rows.view(dt).reshape(h, w, channels).astype(dt.newbyteorder("="), copy=False)


def _open_compressed(msg, bag: Path, topic: str, what: str, data: bytes | None = None):
    raw = bytes(msg.data) if data is None else data
    try:
        img = Image.open(io.BytesIO(raw))
    except (UnidentifiedImageError, OSError):
        raise _fail(
            bag,
            topic,
            f"cannot read the {what} CompressedImage (format {msg.format!r}): not a JPEG or PNG "
            "that PIL can decode",
        ) from None
    return img


def image_size(msg, msgtype: str, bag: Path, topic: str, depth: bool) -> tuple[int, int]:
    """(H, W) of an image message, from its fields or its compressed header (no decoding)."""
    if msgtype == IMAGE:
        return int(msg.height), int(msg.width)
    img = _open_compressed(msg, bag, topic, "depth" if depth else "colour", _payload(msg, depth))
    w, h = img.size
    return int(h), int(w)


def check_color_encoding(msg, msgtype: str, bag: Path, topic: str) -> None:
    """Raises ``InputError`` when a colour message's encoding is not one this module decodes."""
    if msgtype == IMAGE and msg.encoding not in COLOR_ENCODINGS:
        raise _unsupported_colour(bag, topic, msg.encoding)
    if msgtype == COMPRESSED and "compresseddepth" in msg.format.lower():
        raise _unsupported_colour(bag, topic, msg.format)


def check_depth_encoding(msg, msgtype: str, bag: Path, topic: str) -> None:
    """Raises ``InputError`` when a depth message's encoding is not one this module decodes."""
    if msgtype == IMAGE and msg.encoding not in DEPTH_ENCODINGS:
        raise _unsupported_depth(bag, topic, msg.encoding)
    fmt = msg.format.lower() if msgtype == COMPRESSED else ""
    if fmt and "png" not in fmt:  # an empty format is left to the decoder
        raise _unsupported_depth(bag, topic, msg.format)  # JPEG, compressedDepth RVL, ...


def _writable(a: np.ndarray) -> np.ndarray:
    """``a``, or a copy when it is a read-only view of the message's bytes (torch wants to own)."""
    return a if a.flags.writeable else a.copy()


def decode_color(msg, msgtype: str, bag: Path, topic: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a colour message (a writable array)."""
    check_color_encoding(msg, msgtype, bag, topic)
    if msgtype == COMPRESSED:
        img = _open_compressed(msg, bag, topic, "colour")
        try:
            return _writable(np.asarray(img.convert("RGB")))
        except OSError as error:
            raise _fail(bag, topic, f"cannot decode the colour CompressedImage: {error}") from None
    enc = msg.encoding
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}[enc]
    px = _raw_pixels(msg, channels, "u1", bag, topic)
    if enc == "mono8":
        return np.repeat(px, 3, axis=2)
    if enc.startswith("bgr"):
        return _writable(np.ascontiguousarray(px[:, :, 2::-1]))
    return _writable(np.ascontiguousarray(px[:, :, :3]))


def _payload(msg, depth: bool) -> bytes:
    """The image file inside a CompressedImage (compressedDepth prefixes a 12-byte header)."""
    raw = bytes(msg.data)
    if depth and not raw.startswith(_PNG_MAGIC) and raw[_DEPTH_HEADER:].startswith(_PNG_MAGIC):
        return raw[_DEPTH_HEADER:]
    return raw


def decode_depth(msg, msgtype: str, depth_scale: float, bag: Path, topic: str) -> np.ndarray:
    """(H, W) float32 metres of a depth message, 0 = invalid (a writable array)."""
    check_depth_encoding(msg, msgtype, bag, topic)
    if msgtype == IMAGE:
        if msg.encoding == "32FC1":
            depth = _raw_pixels(msg, 1, "f4", bag, topic)[:, :, 0].astype(np.float32)
            depth[~np.isfinite(depth) | (depth < 0)] = 0.0
            return depth
        raw = _raw_pixels(msg, 1, "u2", bag, topic)[:, :, 0]
        return np.divide(raw, np.float32(depth_scale), dtype=np.float32)
    fmt = msg.format.lower()
    img = _open_compressed(msg, bag, topic, "depth", _payload(msg, True))
    if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise _unsupported_depth(bag, topic, f"{msg.format} (a PNG of PIL mode {img.mode})")
    try:
        value = np.asarray(img)
    except OSError as error:
        raise _fail(bag, topic, f"cannot decode the depth CompressedImage: {error}") from None
    if fmt.startswith("32fc1"):  # quantised inverse depth: depth = a / (value - b)
        raw = bytes(msg.data)
        _, quant_a, quant_b = struct.unpack("<iff", raw[:_DEPTH_HEADER])
        v = value.astype(np.float32)
        valid = value > 0
        depth = np.zeros(value.shape, np.float32)
        depth[valid] = quant_a / (v[valid] - quant_b)
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
        return depth
    return np.divide(value, np.float32(depth_scale), dtype=np.float32)
