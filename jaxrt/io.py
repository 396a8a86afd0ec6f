"""Images on disk: ``.exr`` (OpenEXR, float32 R, G, B, linear) and ``.png`` (sRGB, 8 bits, for viewing).

Writes are atomic: the file is written beside its destination and renamed, so an output
is either whole or absent, and an existing file is only replaced by a complete one.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np


def srgb_encode(x):
    """Linear -> sRGB transfer curve, on values clipped to [0, 1]."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(y):
    """sRGB -> linear."""
    y = np.asarray(y, np.float64)
    return np.where(y <= 0.04045, y / 12.92, np.power((y + 0.055) / 1.055, 2.4))


def _check_image(image) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"expected an image of shape (height, width, 3), got {a.shape}")
    return a


def atomic_write(path: str, write) -> None:
    """``write(tmp)`` to a temporary file beside ``path``, then rename it to ``path``: the file
    is whole or untouched (an existing one is replaced only by a complete new one)."""
    d = os.path.dirname(os.path.abspath(path))
    suffix = os.path.splitext(path)[1]
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=d)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_image(path: str | os.PathLike, image) -> None:
    """Write ``image`` (H, W, 3, linear RGB) to ``.exr`` (float32) or ``.png`` (sRGB, 8-bit)."""
    path = os.fspath(path)
    a = _check_image(image)
    ext = os.path.splitext(path)[1].lower()
    if ext == ".exr":
        import OpenEXR

        data = np.ascontiguousarray(a, np.float32)

        def write(tmp):
            channels = {c: np.ascontiguousarray(data[..., i]) for i, c in enumerate("RGB")}
            header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
            with OpenEXR.File(header, channels) as f:
                f.write(tmp)
    elif ext == ".png":
        import skimage.io

        data = np.round(srgb_encode(a) * 255.0).astype(np.uint8)

        def write(tmp):
            skimage.io.imsave(tmp, data, check_contrast=False)
    else:
        raise ValueError(f"{path}: unsupported image type {ext!r} (use .exr or .png)")
    atomic_write(path, write)


def load_image(path: str | os.PathLike) -> np.ndarray:
    """Read an ``.exr`` (as float32 linear RGB) or a ``.png`` (sRGB decoded to linear) as (H, W, 3)."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such image file")
    if ext == ".exr":
        import OpenEXR

        try:
            with OpenEXR.File(path, separate_channels=True) as f:
                ch = f.channels()
                missing = [c for c in "RGB" if c not in ch]
                if missing:
                    raise ValueError(f"{path}: EXR lacks channel(s) {', '.join(missing)} (has {', '.join(ch)})")
                return np.stack([np.asarray(ch[c].pixels, np.float32) for c in "RGB"], axis=-1)
        except ValueError:
            raise
        except Exception as e:
            raise ValueError(f"{path}: cannot read EXR: {e}") from None
    if ext == ".png":
        import skimage.io

        a = np.asarray(skimage.io.imread(path))
        if a.ndim == 2:
            a = a[..., None]
        if a.shape[2] < 3:  # greyscale (and alpha): r = g = b
            a = np.repeat(a[..., :1], 3, axis=2)
        a = a[..., :3]
        scale = 65535.0 if a.dtype == np.uint16 else 255.0
        return srgb_decode(a / scale).astype(np.float32)
    raise ValueError(f"{path}: unsupported image type {ext!r} (use .exr or .png)")
