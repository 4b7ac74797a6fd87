"""Reading images: the pixels as stored, and one sentence (with the real reason) on failure."""

import os
import zlib

import cv2
import numpy as np
import pytest

from flangecal.errors import FileSystemError, InputError
from flangecal.vision.imageio import png_problem, read_image


@pytest.fixture()
def png(tmp_path):
    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur(rng.integers(0, 256, (120, 160), dtype=np.uint8), (0, 0), 2)
    path = tmp_path / "shot.png"
    assert cv2.imwrite(str(path), image)
    return path, image


@pytest.mark.parametrize("ext", [".png", ".tif", ".jpg", ".bmp"])
def test_images_read_as_opencv_reads_them(tmp_path, png, ext):
    """Decoding from the bytes gives what cv2.imread gave, in both modes (16 bit kept)."""
    _, image = png
    for img in (image, cv2.merge([image, image // 2, 255 - image]),
                image.astype(np.uint16) * 257):
        if img.dtype == np.uint16 and ext in (".jpg", ".bmp"):
            continue
        path = tmp_path / f"x{ext}"
        assert cv2.imwrite(str(path), img)
        assert np.array_equal(read_image(path), cv2.imread(str(path), cv2.IMREAD_UNCHANGED))
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH)
        assert np.array_equal(read_image(path, grayscale=True), grey)


def test_a_png_cut_short_or_corrupt_is_one_sentence_and_libpng_stays_quiet(png, tmp_path,
                                                                            capfd):
    """libpng printed "libpng error: Read Error" (or "IDAT: CRC error") on stderr before our
    sentence; the chunk structure is now checked first."""
    path, _ = png
    data = path.read_bytes()
    bad = tmp_path / "bad.png"
    cases = [(data[:n], "cut short") for n in (8, 20, 100, len(data) // 2, len(data) - 12,
                                              len(data) - 1)]
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    cases.append((bytes(flipped), "fails its CRC check"))
    capfd.readouterr()
    for content, reason in cases:
        bad.write_bytes(content)
        with pytest.raises(InputError, match=f"image '{bad}' could not be read as an image: "
                                             f".*{reason}"):
            read_image(bad)
        assert capfd.readouterr().err == "", len(content)


def test_png_problem_walks_the_chunks():
    def chunk(kind: bytes, body: bytes) -> bytes:
        return (len(body).to_bytes(4, "big") + kind + body
                + zlib.crc32(kind + body).to_bytes(4, "big"))

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", b"\0" * 13) + chunk(b"IEND", b"")
    assert png_problem(png) is None and png_problem(png + b"trailing bytes") is None
    assert png_problem(b"GIF89a...") is None  # not a PNG: OpenCV decides
    assert "no IEND chunk" in png_problem(png[:-12])
    assert "inside a chunk that needs 33" in png_problem(png[:30])
    # a damaged critical chunk is refused; a damaged ancillary one libpng drops (pixels intact)
    def damaged(kind: bytes) -> bytes:
        good = chunk(kind, b"x" * 4)
        return good[:-1] + bytes([good[-1] ^ 0xFF])
    with_text = png[:33] + damaged(b"tEXt") + png[33:]
    assert png_problem(with_text) is None
    with_idat = png[:33] + damaged(b"IDAT") + png[33:]
    assert "chunk 'IDAT' at byte 33 fails its CRC check" in png_problem(with_idat)


def test_missing_empty_and_directory(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_image(tmp_path / "none.png")
    with pytest.raises(InputError, match="is a directory, expected an image file"):
        read_image(tmp_path)
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(InputError, match=r"is empty \(0 bytes\)"):
        read_image(tmp_path / "empty.png")
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(InputError, match=r"could not be read as an image \(PNG, TIFF"):
        read_image(tmp_path / "text.png")


@pytest.mark.skipif(not os.path.exists("/proc/self/mem"), reason="needs Linux /proc")
def test_a_file_the_system_refuses_to_read_says_why():
    """An existing file whose read fails (EIO here, even for root) was "could not be read as an
    image"; it is the system's reason now, exit status 74."""
    with pytest.raises(FileSystemError, match=r"^image '/proc/self/mem' cannot be read: "
                                              r"Input/output error\.$") as e:
        read_image("/proc/self/mem")
    assert e.value.exit_code == 74
