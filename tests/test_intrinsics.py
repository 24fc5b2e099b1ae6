"""sfmcli.intrinsics: --K parsing, the EXIF focal-length reader (on JPEGs with hand-built EXIF), the prior."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from sfmcli.errors import InputError
from sfmcli.intrinsics import exif_camera_key, exif_focal_px, parse_K, prior_K, resolve_intrinsics, scale_K

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def tiff_block(entries_ifd0: list, entries_exif: list, endian: str = "<") -> bytes:
    """A TIFF structure with IFD0 (plus a pointer to the Exif IFD) and the Exif IFD.

    Entries are (tag, type, value): type 2 ASCII with a str, 3 SHORT / 4 LONG with an int, 5 RATIONAL with
    (num, den).
    """
    def ifd(entries, offset):
        head = struct.pack(endian + "H", len(entries))
        tail, data = b"", b""
        data_off = offset + 2 + 12 * len(entries) + 4
        for tag, typ, value in entries:
            if typ == 5:
                head += struct.pack(endian + "HHII", tag, typ, 1, data_off + len(data))
                data += struct.pack(endian + "II", *value)
            elif typ == 2:
                text = value.encode() + b"\x00"
                head += struct.pack(endian + "HHII", tag, typ, len(text), data_off + len(data))
                data += text
            elif typ == 3:
                head += struct.pack(endian + "HHIHH", tag, typ, 1, value, 0)
            else:
                head += struct.pack(endian + "HHII", tag, typ, 1, value)
        return head + struct.pack(endian + "I", 0) + tail + data

    order = b"II" if endian == "<" else b"MM"
    header = order + struct.pack(endian + "HI", 42, 8)
    n0 = len(entries_ifd0) + 1
    ifd0_size = 2 + 12 * n0 + 4 + sum(8 if e[1] == 5 else len(e[2]) + 1 if e[1] == 2 else 0 for e in entries_ifd0)
    exif_offset = 8 + ifd0_size
    ifd0 = ifd([*entries_ifd0, (0x8769, 4, exif_offset)], 8)
    return header + ifd0 + ifd(entries_exif, exif_offset)


def jpeg_with_exif(path: Path, tiff: bytes | None, w: int = 64, h: int = 48) -> Path:
    """Write a small JPEG, with an APP1 Exif segment holding `tiff` right after SOI when given."""
    ok, buf = cv2.imencode(".jpg", np.full((h, w), 127, np.uint8))
    data = buf.tobytes()
    if tiff is not None:
        payload = b"Exif\x00\x00" + tiff
        data = data[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + data[2:]
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("text", ["", "1,2,3", "a,b,c,d", "1,2,3,4,5", "0,100,10,10", "-5,5,1,1", "nan,1,1,1"])
def test_parse_K_rejects_malformed(text):
    with pytest.raises(InputError, match="--K1"):
        parse_K(text, "--K1")


def test_parse_K():
    np.testing.assert_array_equal(parse_K(" 800, 810.5,320,240 "),
                                  [[800, 0, 320], [0, 810.5, 240], [0, 0, 1]])


def test_prior_K():
    np.testing.assert_array_equal(prior_K((640, 480)), [[768, 0, 319.5], [0, 768, 239.5], [0, 0, 1]])


@pytest.mark.parametrize("endian", ["<", ">"])
def test_exif_35mm_equivalent(tmp_path, endian):
    path = jpeg_with_exif(tmp_path / "a.jpg", tiff_block([(0x010F, 3, 1)], [(0xA405, 3, 50)], endian))
    expected = 50 * math.hypot(1024, 683) / math.hypot(36, 24)
    assert exif_focal_px(path, 1024, 683) == pytest.approx(expected)


@pytest.mark.parametrize("endian", ["<", ">"])
def test_exif_camera_key(tmp_path, endian):
    entries = [(0x010F, 2, "Canon"), (0x0110, 2, "EOS 5D Mark II")]
    path = jpeg_with_exif(tmp_path / "a.jpg", tiff_block(entries, [(0xA405, 3, 50)], endian))
    assert exif_camera_key(path, 1024, 683) == ("Canon", "EOS 5D Mark II", round(exif_focal_px(path, 1024, 683), 1),
                                                1024, 683)
    assert exif_camera_key(jpeg_with_exif(tmp_path / "b.jpg", tiff_block(entries, [], endian)), 64, 48) is None


@pytest.mark.parametrize("endian", ["<", ">"])
def test_exif_focal_plane_resolution(tmp_path, endian):
    # 35 mm lens, 4000 px per inch on the sensor (unit 2 = inch), image 4000 x 3000 as captured
    exif = [(0x920A, 5, (350, 10)), (0xA20E, 5, (4000, 1)), (0xA210, 3, 2), (0xA002, 4, 4000), (0xA003, 4, 3000)]
    path = jpeg_with_exif(tmp_path / "b.jpg", tiff_block([], exif, endian))
    assert exif_focal_px(path, 4000, 3000) == pytest.approx(35 * 4000 / 25.4)
    # the same EXIF on a file that was resized to 1000 x 750 afterwards
    assert exif_focal_px(path, 1000, 750) == pytest.approx(35 * 4000 / 25.4 / 4)


def test_exif_absent_or_broken(tmp_path):
    assert exif_focal_px(jpeg_with_exif(tmp_path / "plain.jpg", None), 64, 48) is None
    ok, png = cv2.imencode(".png", np.zeros((8, 8), np.uint8))
    (tmp_path / "x.png").write_bytes(png.tobytes())
    assert exif_focal_px(tmp_path / "x.png", 8, 8) is None
    tiff = tiff_block([], [(0xA405, 3, 50)])
    broken = tiff[:20] + b"\xff" * 8 + tiff[28:]  # garbage IFD entry
    assert exif_focal_px(jpeg_with_exif(tmp_path / "broken.jpg", broken), 64, 48) is None
    assert exif_focal_px(jpeg_with_exif(tmp_path / "cut.jpg", tiff[:12]), 64, 48) is None
    (tmp_path / "junk.jpg").write_bytes(b"\xff\xd8\xff\xe1\x00")
    assert exif_focal_px(tmp_path / "junk.jpg", 64, 48) is None
    implausible = jpeg_with_exif(tmp_path / "tiny.jpg", tiff_block([], [(0xA405, 3, 1)]))
    assert exif_focal_px(implausible, 64, 48) is None  # 1 mm equivalent: not a real camera


def test_scale_K_matches_cv2_resize_pixel_centres():
    K = np.array([[1000.0, 0, 511.5], [0, 1000.0, 383.5], [0, 0, 1]])  # principal point at the exact centre
    Ks = scale_K(K, 0.5)
    np.testing.assert_allclose(Ks, [[500, 0, 255.5], [0, 500, 191.5], [0, 0, 1]])


def test_resolve_intrinsics_sources(tmp_path):
    user = parse_K("1000,1000,500,400")
    K, src = resolve_intrinsics(tmp_path / "unused.jpg", (500, 400), K=user, scale=0.5)
    assert src == "user" and K[0, 0] == 500
    exif = jpeg_with_exif(tmp_path / "e.jpg", tiff_block([], [(0xA405, 3, 35)]), w=120, h=80)
    K, src = resolve_intrinsics(exif, (60, 40), scale=0.5)
    assert src == "exif"
    assert K[0, 0] == pytest.approx(0.5 * 35 * math.hypot(120, 80) / math.hypot(36, 24))
    plain = jpeg_with_exif(tmp_path / "p.jpg", None)
    K, src = resolve_intrinsics(plain, (64, 48))
    assert src == "prior"
    np.testing.assert_array_equal(K, prior_K((64, 48)))


def test_dev_photos_without_exif_fall_back_to_prior():
    path = DATA / "fountain-P11" / "images" / "0000.jpg"
    if not path.is_file():
        pytest.skip(f"development data not found at {DATA}")
    assert exif_focal_px(path, 1024, 683) is None
    assert resolve_intrinsics(path, (1024, 683))[1] == "prior"


def test_exif_cameras_group_by_make_model_and_focal(tmp_path):
    from sfmcli.batch import ImageEntry
    from sfmcli.colmap import assign_cameras

    def photo(name: str, make: str, focal35: int | None, w: int = 64) -> ImageEntry:
        exif = [] if focal35 is None else [(0xA405, 3, focal35)]
        path = jpeg_with_exif(tmp_path / name, tiff_block([(0x010F, 2, make)], exif), w=w)
        return ImageEntry(name, path)

    images = [photo("a.jpg", "Canon", 35), photo("b.jpg", "Canon", 35), photo("c.jpg", "Nikon", 35),
              photo("d.jpg", "Canon", 50), photo("e.jpg", "Canon", None), photo("f.jpg", "Canon", None),
              photo("g.jpg", "Canon", 35, w=80)]
    sizes = {e.name: (80 if e.name == "g.jpg" else 64, 48) for e in images}
    cameras = assign_cameras(images, sizes, "exif")
    assert [c.images for c in cameras] == [["a.jpg", "b.jpg"], ["c.jpg"], ["d.jpg"], ["e.jpg"], ["f.jpg"],
                                           ["g.jpg"]]
    assert [c.source for c in cameras] == ["exif", "exif", "exif", "prior", "prior", "exif"]
