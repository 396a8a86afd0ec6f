"""Images on disk: EXR round trips exactly (float32 R, G, B), PNG is sRGB 8-bit, writes are atomic."""

import os

import numpy as np
import OpenEXR
import pytest
import skimage.io

import jaxrt
from jaxrt import io as jio


def _image(seed=0, h=5, w=7):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(h, w, 3)) * 10.0 ** rng.integers(-6, 6, size=(h, w, 3))
    a[0, 0] = [0.0, -0.0, 1e-40]  # zero, negative zero, a float32 subnormal
    a[0, 1] = [65504.0, 3.4e38, -1e-3]
    return a.astype(np.float32)


def test_exr_round_trip_is_exact(tmp_path):
    img = _image()
    jaxrt.save_image(tmp_path / "a.exr", img)
    back = jaxrt.load_image(tmp_path / "a.exr")
    assert back.dtype == np.float32 and back.shape == img.shape
    np.testing.assert_array_equal(back.view(np.uint32), img.view(np.uint32))  # bit for bit
    # float64 input is stored as float32 (the nearest value)
    img64 = img.astype(np.float64) + 1e-12
    jaxrt.save_image(tmp_path / "b.exr", img64)
    np.testing.assert_array_equal(jaxrt.load_image(tmp_path / "b.exr"), img64.astype(np.float32))


def test_exr_has_float_r_g_b_channels_in_the_right_places(tmp_path):
    img = np.zeros((2, 3, 3), np.float32)
    img[0, 2] = [1.0, 2.0, 3.0]  # top row, right column
    jaxrt.save_image(tmp_path / "c.exr", img)
    with OpenEXR.File(str(tmp_path / "c.exr"), separate_channels=True) as f:
        ch = f.channels()
        assert set(ch) == {"R", "G", "B"}
        for name, value in zip("RGB", (1.0, 2.0, 3.0)):
            px = np.asarray(ch[name].pixels)
            assert px.dtype == np.float32 and px.shape == (2, 3)
            assert px[0, 2] == value and px.sum() == value


def test_exr_without_rgb_channels_is_refused(tmp_path):
    p = tmp_path / "y.exr"
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"Y": np.zeros((2, 2), np.float32)}) as f:
        f.write(str(p))
    with pytest.raises(ValueError, match="lacks channel"):
        jaxrt.load_image(p)
    (tmp_path / "junk.exr").write_bytes(b"not an exr file")
    with pytest.raises(ValueError, match="cannot read EXR"):
        jaxrt.load_image(tmp_path / "junk.exr")


def test_png_is_the_srgb_curve_in_8_bits(tmp_path):
    img = np.array([[[0.5, 0.0, 1.0], [0.0031308, 0.2, 0.9]], [[2.0, -1.0, 0.001], [0.04, 0.7, 1e-6]]])
    jaxrt.save_image(tmp_path / "a.png", img)
    raw = skimage.io.imread(tmp_path / "a.png")
    assert raw.dtype == np.uint8 and raw.shape == (2, 2, 3)
    assert raw[0, 0, 0] == 188  # 0.5 linear
    assert tuple(raw[0, 0, 1:]) == (0, 255)
    assert tuple(raw[1, 0, :2]) == (255, 0)  # clipped
    c = np.clip(img, 0, 1)
    srgb = np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)
    np.testing.assert_array_equal(raw, np.round(255 * srgb).astype(np.uint8))
    back = jaxrt.load_image(tmp_path / "a.png")
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, c, atol=0.01)
    # the decode is the inverse of the encode
    x = np.linspace(0, 1, 101)
    np.testing.assert_allclose(jio.srgb_decode(jio.srgb_encode(x)), x, atol=1e-12)


def test_png_of_grey_and_16_bit_files_read_as_rgb(tmp_path):
    skimage.io.imsave(tmp_path / "g.png", np.full((2, 3), 188, np.uint8), check_contrast=False)
    g = jaxrt.load_image(tmp_path / "g.png")
    assert g.shape == (2, 3, 3)
    np.testing.assert_allclose(g, 0.5, atol=0.003)
    skimage.io.imsave(tmp_path / "h.png", np.array([[65535, 0]], np.uint16), check_contrast=False)
    np.testing.assert_allclose(jaxrt.load_image(tmp_path / "h.png"), [[[1.0] * 3, [0.0] * 3]])


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="shape"):
        jaxrt.save_image(tmp_path / "a.exr", np.zeros((4, 4)))
    with pytest.raises(ValueError, match="unsupported"):
        jaxrt.save_image(tmp_path / "a.tiff", np.zeros((2, 2, 3)))
    with pytest.raises(FileNotFoundError):
        jaxrt.load_image(tmp_path / "none.exr")
    (tmp_path / "a.bmp").write_bytes(b"BM")
    with pytest.raises(ValueError, match="unsupported"):
        jaxrt.load_image(tmp_path / "a.bmp")
    assert sorted(os.listdir(tmp_path)) == ["a.bmp"]


class _Boom(RuntimeError):
    pass


@pytest.mark.parametrize("ext", ["exr", "png"])
def test_a_failed_write_leaves_the_old_file_and_no_debris(tmp_path, monkeypatch, ext):
    target = tmp_path / f"img.{ext}"
    old = np.full((2, 2, 3), 0.25, np.float32)
    jaxrt.save_image(target, old)
    before = target.read_bytes()

    # the writer gets halfway (it writes a partial file), then fails
    if ext == "exr":
        class File:
            def __init__(self, *a, **k):
                pass

            def __enter__(self):
                return self

            def __exit__(self, *a):
                return False

            def write(self, path):
                with open(path, "wb") as f:
                    f.write(b"\x76\x2f\x31\x01partial")
                raise _Boom("disk full")

        monkeypatch.setattr(OpenEXR, "File", File)
    else:
        def imsave(path, data, **k):
            with open(path, "wb") as f:
                f.write(b"\x89PNGpartial")
            raise _Boom("disk full")

        monkeypatch.setattr(skimage.io, "imsave", imsave)
    with pytest.raises(_Boom):
        jaxrt.save_image(target, np.ones((2, 2, 3), np.float32))
    assert target.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == [target.name]  # the temporary file is gone
    monkeypatch.undo()
    np.testing.assert_allclose(jaxrt.load_image(target), old, atol=0.01 if ext == "png" else 0)


def test_interrupted_write_cleans_up_too(tmp_path, monkeypatch):
    """KeyboardInterrupt (a BaseException) during a write removes the partial file as well."""
    def imsave(path, data, **k):
        open(path, "wb").close()
        raise KeyboardInterrupt

    monkeypatch.setattr(skimage.io, "imsave", imsave)
    with pytest.raises(KeyboardInterrupt):
        jaxrt.save_image(tmp_path / "x.png", np.zeros((1, 1, 3)))
    assert os.listdir(tmp_path) == []


def test_overwrite_replaces_the_file_whole(tmp_path):
    p = tmp_path / "o.exr"
    jaxrt.save_image(p, np.zeros((3, 3, 3)))
    jaxrt.save_image(p, np.ones((4, 5, 3)))
    np.testing.assert_array_equal(jaxrt.load_image(p), np.ones((4, 5, 3), np.float32))
    assert os.listdir(tmp_path) == ["o.exr"]
