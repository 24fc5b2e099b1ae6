"""Camera intrinsics for a photo: from the user (--K), from the JPEG's EXIF, or a prior.

EXIF is read with a small built-in JPEG/TIFF parser (no PIL): the APP1 "Exif" segment's IFD0 and Exif
sub-IFD are scanned for FocalLengthIn35mmFilm (0xA405), or FocalLength (0x920A) with FocalPlaneXResolution
(0xA20E) and FocalPlaneResolutionUnit (0xA210).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np

from sfmcli.errors import InputError

PRIOR_FOCAL_FACTOR = 1.2  # prior focal length = 1.2 x the longer image side (about a 50 degree field of view)

_TAG_EXIF_IFD = 0x8769
_TAG_MAKE = 0x010F
_TAG_MODEL = 0x0110
_TAG_FOCAL_35MM = 0xA405
_TAG_FOCAL = 0x920A
_TAG_FOCAL_PLANE_XRES = 0xA20E
_TAG_FOCAL_PLANE_UNIT = 0xA210
_TAG_PIXEL_X = 0xA002
_TAG_PIXEL_Y = 0xA003
_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}  # FocalPlaneResolutionUnit -> millimetres per unit
_TYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8}
_FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


def parse_K(text: str, option: str = "--K") -> np.ndarray:
    """Parse "fx,fy,cx,cy" (pixels) into K (3,3); InputError naming `option` when malformed."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 4 or not all(math.isfinite(v) for v in values) or values[0] <= 0 or values[1] <= 0:
        raise InputError(f"{option} must be 'fx,fy,cx,cy' (pixels, positive focal lengths), got {text!r}")
    fx, fy, cx, cy = values
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def centred_K(focal: float, image_size: tuple[int, int]) -> np.ndarray:
    """K (3,3) with focal length `focal` and the principal point at the centre of a (w, h) image, which is
    ((w - 1) / 2, (h - 1) / 2) with pixel centres at integers (COLMAP's (w / 2, h / 2))."""
    w, h = image_size
    return np.array([[focal, 0.0, (w - 1) / 2.0], [0.0, focal, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def prior_K(image_size: tuple[int, int]) -> np.ndarray:
    """Prior intrinsics (3,3) of a (w, h) image: focal 1.2 x max(w, h), principal point at the centre."""
    return centred_K(PRIOR_FOCAL_FACTOR * max(image_size), image_size)


def _exif_tiff_block(path: Path) -> bytes | None:
    """Bytes of the TIFF structure inside the JPEG's APP1 Exif segment, or None (not a JPEG / no EXIF)."""
    with open(path, "rb") as f:
        if f.read(2) != b"\xff\xd8":
            return None
        while True:
            marker = f.read(2)
            if len(marker) < 2 or marker[0] != 0xFF:
                return None
            if marker[1] in (0xD8, 0x01) or 0xD0 <= marker[1] <= 0xD7:  # markers without a length
                continue
            if marker[1] in (0xDA, 0xD9):  # start of scan / end of image: no more metadata
                return None
            size_bytes = f.read(2)
            if len(size_bytes) < 2:
                return None
            size = struct.unpack(">H", size_bytes)[0]
            if size < 2:
                return None
            data = f.read(size - 2)
            if marker[1] == 0xE1 and data.startswith(b"Exif\x00\x00"):
                return data[6:]


def _read_ifd(tiff: bytes, offset: int, endian: str) -> dict[int, object]:
    """Tag -> value (int, float, str for ASCII, or tuple when count > 1) of the IFD at `offset`; bad entries
    skipped."""
    tags: dict[int, object] = {}
    (count,) = struct.unpack_from(endian + "H", tiff, offset)
    for i in range(count):
        entry = offset + 2 + 12 * i
        tag, typ, n = struct.unpack_from(endian + "HHI", tiff, entry)
        size = _TYPE_SIZES.get(typ, 0) * n
        if size == 0 or typ == 7:  # UNDEFINED: not needed here
            continue
        data_off = entry + 8 if size <= 4 else struct.unpack_from(endian + "I", tiff, entry + 8)[0]
        if data_off + size > len(tiff):
            continue
        if typ == 2:
            tags[tag] = tiff[data_off:data_off + size].split(b"\x00")[0].decode("latin-1").strip()
            continue
        if typ in (5, 10):  # (signed) RATIONAL
            fmt = endian + ("I" if typ == 5 else "i") * (2 * n)
            raw = struct.unpack_from(fmt, tiff, data_off)
            values = tuple(raw[2 * k] / raw[2 * k + 1] if raw[2 * k + 1] else 0.0 for k in range(n))
        else:
            code = {1: "B", 3: "H", 4: "I", 6: "b", 8: "h", 9: "i", 11: "f", 12: "d"}[typ]
            values = struct.unpack_from(endian + code * n, tiff, data_off)
        tags[tag] = values[0] if n == 1 else values
    return tags


def read_exif_tags(path: str | Path) -> dict[int, object]:
    """IFD0 and Exif sub-IFD numeric tags of a JPEG, merged ({} when absent or unreadable)."""
    try:
        tiff = _exif_tiff_block(Path(path))
        if tiff is None or len(tiff) < 8 or tiff[:2] not in (b"II", b"MM"):
            return {}
        endian = "<" if tiff[:2] == b"II" else ">"
        tags = _read_ifd(tiff, struct.unpack_from(endian + "I", tiff, 4)[0], endian)
        exif_offset = tags.get(_TAG_EXIF_IFD)
        if isinstance(exif_offset, int) and 0 < exif_offset < len(tiff):
            tags.update(_read_ifd(tiff, exif_offset, endian))
        return tags
    except (OSError, struct.error, KeyError, ValueError):
        return {}


def exif_focal_px(path: str | Path, w: int, h: int) -> float | None:
    """Focal length in pixels for the (w, h) image at `path` from its EXIF, or None when not available.

    FocalLengthIn35mmFilm is converted through the full-frame diagonal (CIPA definition):
    f_px = f35 * hypot(w, h) / hypot(36, 24). Otherwise FocalLength (mm) x FocalPlaneXResolution (pixels per
    unit), rescaled when the EXIF pixel size (0xA002, 0xA003) differs from (w, h). Implausible values (outside
    0.1-10 x the longer side) are rejected.
    """
    return _focal_px(read_exif_tags(path), w, h)


def _focal_px(tags: dict[int, object], w: int, h: int) -> float | None:
    """`exif_focal_px` from the image's EXIF `tags`."""
    f_px = None
    f35 = tags.get(_TAG_FOCAL_35MM)
    if isinstance(f35, (int, float)) and f35 > 0:
        f_px = float(f35) * math.hypot(w, h) / _FULL_FRAME_DIAGONAL_MM
    else:
        focal = tags.get(_TAG_FOCAL)
        xres = tags.get(_TAG_FOCAL_PLANE_XRES)
        unit_mm = _UNIT_MM.get(tags.get(_TAG_FOCAL_PLANE_UNIT, 2))
        if isinstance(focal, float) and isinstance(xres, float) and focal > 0 and xres > 0 and unit_mm:
            f_px = focal * xres / unit_mm
            exif_w, exif_h = tags.get(_TAG_PIXEL_X), tags.get(_TAG_PIXEL_Y)
            if isinstance(exif_w, int) and isinstance(exif_h, int) and min(exif_w, exif_h) > 0:
                f_px *= max(w, h) / max(exif_w, exif_h)  # the file was resized after capture
    if f_px is None or not 0.1 * max(w, h) <= f_px <= 10 * max(w, h):
        return None
    return f_px


def exif_camera_key(path: str | Path, w: int, h: int) -> tuple | None:
    """What identifies the camera of the (w, h) image at `path`: (make, model, focal length in pixels to
    0.1 px, w, h) from its EXIF, or None when it has no usable focal length."""
    tags = read_exif_tags(path)
    f_px = _focal_px(tags, w, h)
    if f_px is None:
        return None
    return str(tags.get(_TAG_MAKE, "")), str(tags.get(_TAG_MODEL, "")), round(f_px, 1), w, h


def scale_K(K: np.ndarray, scale: float) -> np.ndarray:
    """K (3,3) of the original image -> K of the image resized by `scale` (pixel centres at integers)."""
    S = np.array([[scale, 0.0, 0.5 * scale - 0.5], [0.0, scale, 0.5 * scale - 0.5], [0.0, 0.0, 1.0]])
    return S @ np.asarray(K, dtype=np.float64)


def resolve_intrinsics(path: str | Path, image_size: tuple[int, int], K: np.ndarray | None = None,
                       scale: float = 1.0) -> tuple[np.ndarray, str]:
    """Intrinsics (3,3) of the loaded image and their source: "user" (K given), "exif" or "prior".

    `image_size` is the (w, h) of the loaded image, `scale` = loaded / original size. A user K and the
    EXIF focal length refer to the original image and are scaled to the loaded one; the prior is computed
    on the loaded image directly.
    """
    if K is not None:
        return scale_K(K, scale), "user"
    w, h = image_size
    orig_w, orig_h = round(w / scale), round(h / scale)
    f = exif_focal_px(path, orig_w, orig_h)
    if f is not None:
        return scale_K(centred_K(f, (orig_w, orig_h)), scale), "exif"
    return prior_K(image_size), "prior"
