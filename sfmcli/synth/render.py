"""Renderer of textured piecewise-planar 3D scenes with known cameras (numpy + OpenCV, no OpenGL).

A scene is a list of textured quads: a ground or floor, walls, boxes at various depths and free-standing
panels. For each camera every quad's depth is computed analytically per pixel (ray / plane intersection), a
z-buffer keeps the nearest surface, and the winning pixels sample the quad's texture through a mip-mapped
lookup (cv2.remap, wrapping around for repeated textures). Each view then gets mild photometric changes
(gain, white balance, gamma, blur, noise). Cameras are pinhole, OpenCV convention (x right, y down, z
forward, pixel centres at integer coordinates), poses world-to-camera: X_cam = R X_world + t.

`render_scene(seed, num_views, image_size, ...) -> Scene`; `write_scene(scene, out_dir)` writes
`images/*.png`, `cameras.txt` and `pairs_with_gt.txt`.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sfmcli.datasets.cameras import Camera, write_cameras
from sfmcli.datasets.pairs import PairGT, relative_pose, write_pairs
from sfmcli.errors import InputError
from sfmcli.features import load_image
from sfmcli.io import atomic_write

# scikit-image sample photos used as textures by default (read from its package data folder); all public
# domain, CC0 or "no known copyright restrictions" per skimage.data's docstrings (the Middlebury
# motorcycle_left.png states no licence, so it is left out; pass --textures to use other photos)
DEFAULT_TEXTURES = ("astronaut.png", "brick.png", "camera.png", "chelsea.png", "coffee.png", "coins.png",
                    "grass.png", "gravel.png", "hubble_deep_field.jpg", "ihc.png", "rocket.jpg", "text.png")
# among those, the ones that look like ground / floor materials
GROUND_TEXTURES = ("grass.png", "gravel.png", "brick.png")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")
LAYOUTS = ("indoor", "outdoor")
NEAR = 0.05  # near clipping distance (scene units, metres)


@dataclass
class Texture:
    """A texture photo: `image` (H,W,3) uint8 BGR, `name` its file name."""

    name: str
    image: np.ndarray


@dataclass
class Quad:
    """A textured planar parallelogram origin + a*u + b*v (a, b in [0, 1]) in world coordinates, with a
    mip pyramid of its (tinted, shaded) texture `levels` tiled `reps` = (along u, along v) times.
    `one_sided` quads (faces of closed boxes) are culled when seen from behind; with a `shuffle` seed every
    tile shows the texture with its own random offset and mirroring, so the tiling is not periodic."""

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    levels: list[np.ndarray]
    reps: tuple[float, float]
    one_sided: bool = False  # visible only from the side u x v points to (box faces)
    shuffle: int | None = None  # tiles get random offsets / mirroring from this seed (None: exact repetition)
    texture: str = ""  # file name of the source photo

    @property
    def corners(self) -> np.ndarray:
        """(4,3) corners in order origin, +u, +u+v, +v."""
        o, u, v = self.origin, self.u, self.v
        return np.stack([o, o + u, o + u + v, o + v])


@dataclass
class Scene:
    """A rendered scene: `images` (H,W,3) uint8 BGR, `depths` (H,W) float32 camera z (inf for sky),
    `cameras`, the `layout` ("indoor"/"outdoor"), the `quads` and the `seed` that produced it."""

    images: list[np.ndarray]
    depths: list[np.ndarray]
    cameras: list[Camera]
    layout: str
    seed: int
    quads: list[Quad] = field(repr=False, default_factory=list)

    def relative_pose(self, i: int, j: int) -> np.ndarray:
        """T_0to1 (4,4) mapping camera-i coordinates to camera-j coordinates."""
        a, b = self.cameras[i], self.cameras[j]
        return relative_pose(a.R, a.t, b.R, b.t)


def skimage_data_dir() -> Path:
    """Folder of the sample photos that scikit-image ships with its package."""
    import skimage

    return Path(os.path.dirname(skimage.__file__)) / "data"


@functools.lru_cache(maxsize=8)
def _load_textures_cached(folder: str | None, max_side: int) -> tuple[Texture, ...]:
    if folder is None:
        root = skimage_data_dir()
        paths = [root / name for name in DEFAULT_TEXTURES if (root / name).is_file()]
        if not paths:
            raise InputError(f"no scikit-image sample photos found in {root}; pass --textures DIR")
    else:
        root = Path(folder)
        if not root.is_dir():
            raise InputError(f"textures folder not found: {root}")
        paths = sorted(p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not paths:
            raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in textures folder {root}")
    textures = []
    for p in paths:
        img = load_image(p, max_size=max_side, grayscale=False).image
        if min(img.shape[:2]) < 16:
            raise InputError(f"texture image too small (needs at least 16x16 pixels): {p}")
        textures.append(Texture(p.name, img))
    return tuple(textures)


def load_textures(folder: str | os.PathLike | None = None, max_side: int = 1024) -> list[Texture]:
    """Texture photos from `folder` (every image file in it), or scikit-image's sample photos when None;
    each downscaled so that its longer side is at most `max_side`. InputError if none can be used."""
    return list(_load_textures_cached(None if folder is None else str(folder), max_side))


def _mip_levels(image: np.ndarray) -> list[np.ndarray]:
    """Mip pyramid (halving until the shorter side is below 8 px) of a uint8 BGR texture."""
    levels = [image]
    while min(levels[-1].shape[:2]) >= 16:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def _texture_variant(tex: Texture, rng: np.random.Generator, shade: float, crop: bool = True) -> list[np.ndarray]:
    """A random crop / flip / quarter-turn of `tex`, tinted and multiplied by `shade`, as a mip pyramid."""
    img = tex.image
    h, w = img.shape[:2]
    if crop:
        cw, ch = int(w * rng.uniform(0.5, 1.0)), int(h * rng.uniform(0.5, 1.0))
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        img = img[y0:y0 + ch, x0:x0 + cw]
    turn = int(rng.integers(0, 4))
    if turn:
        img = cv2.rotate(img, (cv2.ROTATE_90_CLOCKWISE, cv2.ROTATE_180, cv2.ROTATE_90_COUNTERCLOCKWISE)[turn - 1])
    if rng.random() < 0.5:
        img = cv2.flip(img, 1)
    gains = shade * rng.uniform(0.8, 1.2, 3)
    return _mip_levels(cv2.transform(np.ascontiguousarray(img), np.diag(gains)))


class _SceneBuilder:
    """Collects quads for one scene, with shading from one directional light and box obstacles."""

    def __init__(self, rng: np.random.Generator, textures: list[Texture], repeat: float, periodic: float):
        self.rng = rng
        self.periodic = periodic  # probability that a tiled quad repeats its texture exactly
        self.textures = textures
        self.repeat = repeat
        self.quads: list[Quad] = []
        self.boxes: list[tuple[np.ndarray, np.ndarray, float]] = []  # (centre xyz, half sizes, yaw)
        light = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 2.0)])
        self.light = light / np.linalg.norm(light)
        ground = [t for t in textures if t.name in GROUND_TEXTURES]
        self.ground_textures = ground or textures

    def pick(self, ground: bool = False) -> Texture:
        pool = self.ground_textures if ground else self.textures
        return pool[int(self.rng.integers(len(pool)))]

    def add(self, origin, u, v, tile: float | tuple[float, float] | None = None, ground: bool = False,
            crop: bool = True, one_sided: bool = False) -> None:
        """Add the quad origin + a*u + b*v; `tile` = texture tile size in metres (None: one tile)."""
        origin, u, v = (np.asarray(x, np.float64) for x in (origin, u, v))
        n = np.cross(u, v)
        n /= np.linalg.norm(n)
        shade = 0.55 + 0.45 * abs(float(n @ self.light))
        tex = self.pick(ground)
        levels = _texture_variant(tex, self.rng, shade, crop)
        shuffle = None
        if tile is None:
            reps = (1.0, 1.0)
        else:
            tu, tv = (tile, tile) if np.isscalar(tile) else tile
            reps = (max(1.0, np.linalg.norm(u) / tu * self.repeat), max(1.0, np.linalg.norm(v) / tv * self.repeat))
            if self.rng.random() >= self.periodic or ground:  # grass / gravel / floors never repeat exactly
                shuffle = int(self.rng.integers(1, 2**31))
        self.quads.append(Quad(origin, u, v, levels, reps, one_sided, shuffle, tex.name))

    def add_box(self, centre_xy, half: np.ndarray, yaw: float, z0: float = 0.0, tile: float | None = None) -> None:
        """An upright box standing at height z0: four side faces and a top, the same texture style."""
        c, s = math.cos(yaw), math.sin(yaw)
        ax, ay = np.array([c, s, 0.0]) * half[0], np.array([-s, c, 0.0]) * half[1]
        up = np.array([0.0, 0.0, 2 * half[2]])
        base = np.array([centre_xy[0], centre_xy[1], z0])
        corners = [base - ax - ay, base + ax - ay, base + ax + ay, base - ax + ay]
        for k in range(4):
            self.add(corners[k], corners[(k + 1) % 4] - corners[k], up, tile, one_sided=True)
        self.add(corners[0] + up, 2 * ax, 2 * ay, tile, one_sided=True)  # u x v points outwards
        self.boxes.append((base + up / 2, half.copy(), yaw))

    def inside_box(self, p: np.ndarray, margin: float) -> bool:
        """Whether world point p (3,) is within `margin` of any box."""
        for centre, half, yaw in self.boxes:
            c, s = math.cos(yaw), math.sin(yaw)
            d = p - centre
            local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
            if np.all(np.abs(local) <= half + margin):
                return True
        return False

    def blocked(self, a: np.ndarray, b: np.ndarray, margin: float) -> bool:
        """Whether the first half of the segment a -> b (world) passes through a box (sampled at 16 points)."""
        return any(self.inside_box(a + (b - a) * s, margin) for s in np.linspace(0.0, 0.5, 16))


def _build_outdoor(b: _SceneBuilder) -> dict:
    """Ground, a ring of distant facades, buildings and panels near the centre. Returns camera ranges."""
    rng = b.rng
    size = 140.0
    b.add([-size / 2, -size / 2, 0], [size, 0, 0], [0, size, 0], tile=rng.uniform(1.5, 6.0), ground=True)
    radius, walls = rng.uniform(32, 50), int(rng.integers(6, 11))
    angles = np.sort(rng.uniform(0, 2 * np.pi, walls)) if rng.random() < 0.5 else \
        np.linspace(0, 2 * np.pi, walls, endpoint=False) + rng.uniform(0, 2 * np.pi)
    for k in range(walls):
        a0, a1 = angles[k], angles[(k + 1) % walls] + (2 * np.pi if k == walls - 1 else 0)
        p0 = radius * np.array([math.cos(a0), math.sin(a0), 0])
        p1 = radius * np.array([math.cos(a1), math.sin(a1), 0])
        b.add(p0, p1 - p0, [0, 0, rng.uniform(8, 25)], tile=(rng.uniform(4, 16), rng.uniform(4, 16)))
    for _ in range(int(rng.integers(3, 9))):
        r, a = rng.uniform(0, 9), rng.uniform(0, 2 * np.pi)
        half = np.array([rng.uniform(0.5, 2.5), rng.uniform(0.5, 2.5), rng.uniform(0.5, 3.5)])
        b.add_box([r * math.cos(a), r * math.sin(a)], half, rng.uniform(0, np.pi),
                  tile=rng.uniform(1.5, 6.0) if rng.random() < 0.6 else None)
    for _ in range(int(rng.integers(0, 4))):
        r, a, yaw = rng.uniform(2, 12), rng.uniform(0, 2 * np.pi), rng.uniform(0, np.pi)
        w, h, z0 = rng.uniform(1, 3.5), rng.uniform(1, 3), rng.uniform(0, 1.5)
        d = np.array([math.cos(yaw), math.sin(yaw), 0]) * w
        b.add(np.array([r * math.cos(a), r * math.sin(a), z0]) - d / 2, d, [0, 0, h])
    return {"target": np.array([0.0, 0.0, rng.uniform(0.5, 2.5)]), "target_jitter": 3.0,
            "distance": (11.0, 22.0), "height": (1.2, 6.0), "bounds": radius - 3.0}


def _build_indoor(b: _SceneBuilder) -> dict:
    """A closed room (floor, ceiling, four walls, posters) with furniture-like boxes. Returns camera ranges."""
    rng = b.rng
    sx, sy, h = rng.uniform(6, 12), rng.uniform(6, 12), rng.uniform(2.6, 3.6)
    b.add([-sx / 2, -sy / 2, 0], [sx, 0, 0], [0, sy, 0], tile=rng.uniform(0.5, 2.0), ground=True)
    b.add([-sx / 2, -sy / 2, h], [sx, 0, 0], [0, sy, 0], tile=rng.uniform(1.0, 4.0))
    corners = [np.array(c, np.float64) for c in ((-sx / 2, -sy / 2, 0), (sx / 2, -sy / 2, 0),
                                                  (sx / 2, sy / 2, 0), (-sx / 2, sy / 2, 0))]
    for k in range(4):
        p0, p1 = corners[k], corners[(k + 1) % 4]
        b.add(p0, p1 - p0, [0, 0, h], tile=(rng.uniform(1.0, 5.0), rng.uniform(1.0, 5.0)))
        for _ in range(int(rng.integers(0, 3))):  # posters slightly in front of the wall
            d = (p1 - p0) / np.linalg.norm(p1 - p0)
            inward = np.array([-d[1], d[0], 0.0])
            w, ph = rng.uniform(0.5, 2.0), rng.uniform(0.5, 1.6)
            s = rng.uniform(0, np.linalg.norm(p1 - p0) - w)
            origin = p0 + d * s + inward * 0.01 + np.array([0, 0, rng.uniform(0.3, h - ph - 0.1)])
            b.add(origin, d * w, [0, 0, ph], crop=True)
    for _ in range(int(rng.integers(3, 8))):
        half = np.array([rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), rng.uniform(0.2, 1.0)])
        xy = [rng.uniform(-sx / 2 + 1, sx / 2 - 1), rng.uniform(-sy / 2 + 1, sy / 2 - 1)]
        b.add_box(xy, half, rng.uniform(0, np.pi), tile=rng.uniform(0.3, 1.5) if rng.random() < 0.5 else None)
    target = np.array([rng.uniform(-sx / 4, sx / 4), rng.uniform(-sy / 4, sy / 4), rng.uniform(0.7, 1.5)])
    return {"target": target, "target_jitter": 0.5, "distance": (2.0, 4.5), "height": (1.0, 1.8),
            "room": (sx / 2 - 0.3, sy / 2 - 0.3)}


def look_at(center: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R (3,3), t (3,)) of a camera at `center` looking at `target`, world z up."""
    f = target - center
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r = r / np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    a = math.radians(roll_deg)
    roll = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    R = roll @ R
    return R, -R @ center


def _place_cameras(b: _SceneBuilder, spec: dict, num_views: int, max_rotation_deg: float,
                   intrinsics: list[np.ndarray], image_size: tuple[int, int]) -> list[Camera]:
    """Cameras on an arc of `max_rotation_deg` around a target, with jitter in distance, height, aim and roll
    that grows with the arc (small arcs give near-identical viewpoints); kept out of boxes, inside the room
    (indoor) and with an unblocked view of the target."""
    rng = b.rng
    spread = math.radians(max_rotation_deg)
    jitter = min(max(max_rotation_deg / 30.0, 0.1), 1.0)
    for _attempt in range(200):
        target = spec["target"] + rng.uniform(-1, 1, 3) * spec["target_jitter"] * np.array([1, 1, 0.2])
        dist, height = rng.uniform(*spec["distance"]), rng.uniform(*spec["height"])
        phi0 = rng.uniform(0, 2 * np.pi)
        cams, ok = [], True
        for i in range(num_views):
            frac = 0.5 if num_views == 1 else i / (num_views - 1)
            phi = phi0 + spread * (frac - 0.5) + rng.normal(0, 0.02 * jitter)
            d = dist * (1 + rng.uniform(-0.15, 0.15) * jitter)
            c = target + np.array([d * math.cos(phi), d * math.sin(phi), 0.0])
            c[2] = height + rng.uniform(-0.15, 0.15) * jitter * spec["height"][1]
            aim = target + rng.normal(0, 0.03 * jitter * dist, 3)
            if "room" in spec and (abs(c[0]) > spec["room"][0] or abs(c[1]) > spec["room"][1]):
                ok = False
            elif "bounds" in spec and np.hypot(c[0], c[1]) > spec["bounds"]:
                ok = False
            elif b.inside_box(c, 0.4) or b.blocked(c, aim, 0.05):
                ok = False
            if not ok:
                break
            R, t = look_at(c, aim, rng.normal(0, 3.0 * jitter))
            cams.append(Camera(f"{i:04d}.png", intrinsics[i], R, t, *image_size))
        if ok:
            return cams
    raise RuntimeError("could not place cameras in the scene")  # practically unreachable


def _intrinsics(rng: np.random.Generator, image_size: tuple[int, int], fov_deg: tuple[float, float]) -> np.ndarray:
    """K (3,3) with a horizontal field of view drawn from `fov_deg`, square pixels, centre near the middle."""
    w, h = image_size
    f = (w / 2) / math.tan(math.radians(rng.uniform(*fov_deg)) / 2)
    cx, cy = (w - 1) / 2 + rng.uniform(-0.02, 0.02) * w, (h - 1) / 2 + rng.uniform(-0.02, 0.02) * h
    return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])


def _clip_near(points: np.ndarray, near: float) -> np.ndarray:
    """Clip a convex polygon (M,3) in camera coordinates to z >= near (Sutherland-Hodgman)."""
    out = []
    for k in range(len(points)):
        p, q = points[k], points[(k + 1) % len(points)]
        pin, qin = p[2] >= near, q[2] >= near
        if pin:
            out.append(p)
        if pin != qin:
            s = (near - p[2]) / (q[2] - p[2])
            out.append(p + s * (q - p))
    return np.array(out).reshape(-1, 3)


def _sky(camera: Camera) -> np.ndarray:
    """Sky colour (H,W,3) float32 BGR of every pixel from the world elevation of its ray (computed on a
    coarse grid and upsampled; it is smooth)."""
    step = 8
    gx, gy = np.meshgrid(np.arange(0, camera.width + step, step), np.arange(0, camera.height + step, step))
    rays = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], 1) @ np.linalg.inv(camera.K).T
    d = rays @ camera.R  # world directions (R^T r)
    elev = np.sqrt(np.clip(d[:, 2] / np.linalg.norm(d, axis=1), 0, 1))[:, None]
    horizon, zenith = np.array([225.0, 215.0, 200.0]), np.array([200.0, 140.0, 80.0])
    coarse = (horizon * (1 - elev) + zenith * elev).reshape(*gx.shape, 3).astype(np.float32)
    full = cv2.resize(coarse, (gx.shape[1] * step, gx.shape[0] * step), interpolation=cv2.INTER_LINEAR)
    return full[:camera.height, :camera.width]


def _shuffle_tiles(s: np.ndarray, t: np.ndarray, tw: int, th: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Texture coordinates (N,) with every tile (tw x th texels) randomly mirrored and offset (hashed from
    the tile index and `seed`), which breaks the periodicity of a tiled texture."""
    iu, iv = np.floor(s / tw), np.floor(t / th)
    su, tv = s - iu * tw, t - iv * th
    h = (iu.astype(np.int64) * 73856093) ^ (iv.astype(np.int64) * 19349663) ^ seed
    h = (h * 2654435761) & 0xFFFFFFFF
    h2 = (h * 2246822519 + 3266489917) & 0xFFFFFFFF
    su = np.where(h & 1, tw - su, su) + (h >> 8 & 0xFFFF) / 65536.0 * tw
    tv = np.where(h & 2, th - tv, tv) + (h2 >> 8 & 0xFFFF) / 65536.0 * th
    return su, tv


def _wrap(x: np.ndarray, period: int) -> np.ndarray:
    """x modulo period as float32 (texture coordinates; cheaper than np.mod)."""
    return (x - np.floor(x * (1.0 / period)) * period).astype(np.float32)


def _sample(tex: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping lookup of texture (H,W,3) at float32 coordinates mx, my (N,) -> (N,3) float32."""
    n = len(mx)
    rows = -(-n // 4096)
    pad = rows * 4096 - n  # cv2.remap needs maps shorter than 32767 per side
    mx = np.pad(mx.ravel(), (0, pad)).reshape(rows, -1)
    my = np.pad(my.ravel(), (0, pad)).reshape(rows, -1)
    out = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, 3)[:n].astype(np.float32)


def render_view(quads: list[Quad], camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Render `quads` seen by `camera`: colour (H,W,3) float32 BGR in [0,255] and depth (H,W) float32
    (camera z, inf where no surface is hit)."""
    w, h = camera.width, camera.height
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    xr = ((np.arange(w) - cx) / fx).astype(np.float64)
    yr = ((np.arange(h) - cy) / fy).astype(np.float64)
    xr32, yr32 = xr.astype(np.float32), yr.astype(np.float32)
    zbuf = np.full((h, w), np.inf, np.float32)
    ids = np.full((h, w), -1, np.int32)
    geo = []
    center = camera.center
    for k, q in enumerate(quads):
        if q.one_sided and (center - q.origin) @ np.cross(q.u, q.v) <= 0:
            geo.append(None)
            continue
        Pc = q.corners @ camera.R.T + camera.t
        clipped = _clip_near(Pc, NEAR)
        if len(clipped) < 3:
            geo.append(None)
            continue
        pix = clipped[:, :2] / clipped[:, 2:] * [fx, fy] + [cx, cy]
        x0, y0 = np.floor(pix.min(0)).astype(int) - 1
        x1, y1 = np.ceil(pix.max(0)).astype(int) + 2
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x0 >= x1 or y0 >= y1:
            geo.append(None)
            continue
        org, U, V = Pc[0], Pc[1] - Pc[0], Pc[3] - Pc[0]
        n = np.cross(U, V)
        a = np.cross(V, n) / (U @ np.cross(V, n))  # dual basis: alpha = a . (X - O), beta = b . (X - O)
        bb = np.cross(n, U) / (V @ np.cross(n, U))
        xs, ys = xr32[None, x0:x1], yr32[y0:y1, None]
        n0, n1, n2, a0, a1, a2, b0, b1, b2 = (float(v) for v in (*n, *a, *bb))  # keep float32 maths
        with np.errstate(divide="ignore", invalid="ignore"):
            z = float(n @ org) / (n0 * xs + n1 * ys + n2)
            alpha = z * (a0 * xs + a1 * ys + a2) - float(a @ org)
            beta = z * (b0 * xs + b1 * ys + b2) - float(bb @ org)
            sub = zbuf[y0:y1, x0:x1]
            win = (z > NEAR) & (alpha >= 0) & (alpha <= 1) & (beta >= 0) & (beta <= 1) & (z < sub)
        np.copyto(sub, z, where=win)
        np.copyto(ids[y0:y1, x0:x1], k, where=win)
        geo.append((x0, y0, x1, y1, org, n, a, bb))
    color = np.empty((h, w, 3), np.float32)
    for k, q in enumerate(quads):
        if geo[k] is None:
            continue
        x0, y0, x1, y1, org, n, a, bb = geo[k]
        py, px = np.nonzero(ids[y0:y1, x0:x1] == k)
        if len(px) == 0:
            continue
        py += y0
        px += x0
        xs, ys, z = xr[px], yr[py], zbuf[py, px].astype(np.float64)
        alpha = z * (a[0] * xs + a[1] * ys + a[2]) - a @ org
        beta = z * (bb[0] * xs + bb[1] * ys + bb[2]) - bb @ org
        th, tw = q.levels[0].shape[:2]
        s, t = alpha * tw * q.reps[0], beta * th * q.reps[1]
        if q.shuffle is not None:
            s, t = _shuffle_tiles(s, t, tw, th, q.shuffle)
        # mip level from the texel footprint of one pixel (geometric mean of the two axes)
        texels_per_m = max(tw * q.reps[0] / np.linalg.norm(q.u), th * q.reps[1] / np.linalg.norm(q.v))
        ray_norm = np.sqrt(xs * xs + ys * ys + 1)
        cos = np.abs(n[0] * xs + n[1] * ys + n[2]) / (np.linalg.norm(n) * ray_norm)
        foot = texels_per_m * z * ray_norm / fx / np.sqrt(np.maximum(cos, 1e-3))
        level = np.clip(np.log2(np.maximum(foot, 1e-6)), 0, len(q.levels) - 1)
        base = np.minimum(np.floor(level).astype(int), len(q.levels) - 1)
        out = np.empty((len(px), 3), np.float32)
        for lv in range(int(base.min()), int(base.max()) + 1):
            sel = base == lv
            if not sel.any():
                continue
            mix = (level[sel] - lv)[:, None].astype(np.float32)
            samples = []
            for li in (lv, min(lv + 1, len(q.levels) - 1)):
                tex = q.levels[li]
                sx, sy = tex.shape[1] / tw, tex.shape[0] / th
                # pyrDown keeps pixel centres at 2i; wrap here as remap works in 16-bit fixed point
                mx, my = _wrap(s[sel] * sx, tex.shape[1]), _wrap(t[sel] * sy, tex.shape[0])
                samples.append(_sample(tex, mx, my))
            out[sel] = samples[0] * (1 - mix) + samples[1] * mix
        color[py, px] = out
    sky = ids < 0
    if sky.any():
        color[sky] = _sky(camera)[sky]
    return color, zbuf


def photometric(image: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """Mild per-view camera changes on a float BGR image (H,W,3) in [0,255] -> uint8: gain, white balance,
    gamma, optional Gaussian blur and sensor noise, all scaled by `strength` (0 = none)."""
    img = np.clip(image + 0.5, 0, 255).astype(np.uint8)
    if strength <= 0:
        return img
    gain = 1 + strength * rng.uniform(-0.25, 0.25)
    wb = 1 + strength * rng.uniform(-0.05, 0.05, 3)
    gamma = math.exp(strength * rng.uniform(-0.2, 0.2))
    levels = np.arange(256, dtype=np.float64)[:, None] / 255.0
    lut = np.clip(255.0 * np.clip(levels * gain * wb, 0, 1) ** gamma + 0.5, 0, 255).astype(np.uint8)
    img = cv2.LUT(img, lut.reshape(256, 1, 3))
    if rng.random() < 0.5:
        img = cv2.GaussianBlur(img, (0, 0), 0.3 + strength * rng.uniform(0, 0.7))
    noise = rng.standard_normal(img.shape, dtype=np.float32) * np.float32(strength * rng.uniform(0.5, 3.0))
    noise += img
    noise += 0.5
    return np.clip(noise, 0, 255, out=noise).astype(np.uint8)


def render_scene(seed: int, num_views: int = 2, image_size: tuple[int, int] = (640, 480),
                 layout: str = "auto", max_rotation_deg: float = 30.0, fov_deg: tuple[float, float] = (45, 75),
                 repeat: float = 1.0, textures: str | os.PathLike | list[Texture] | None = None,
                 photometric_strength: float = 1.0, shared_intrinsics: bool = True, periodic: float = 0.2) -> Scene:
    """Build and render a random scene, deterministic in `seed`.

    `image_size` (w, h); `layout` "indoor", "outdoor" or "auto" (drawn from the seed); cameras lie on an arc
    spanning `max_rotation_deg` around a target (views 0 and num_views-1 are about that far apart in
    rotation); `fov_deg` horizontal field-of-view range; `repeat` multiplies how often textures tile;
    `textures` a folder, loaded textures or None for scikit-image's photos; `shared_intrinsics` gives all
    views the same K (otherwise each view draws its own focal length); `periodic` is the probability that a
    tiled wall or box face repeats its texture exactly (otherwise its tiles are shuffled): exact repetition makes
    consistent but wrong matches, one tile period off.
    """
    if layout not in (*LAYOUTS, "auto"):
        raise InputError(f"unknown layout {layout!r}; expected one of {', '.join((*LAYOUTS, 'auto'))}")
    if num_views < 1:
        raise InputError(f"number of views must be at least 1, got {num_views}")
    w, h = image_size
    if w < 16 or h < 16:
        raise InputError(f"image size must be at least 16x16, got {w}x{h}")
    texs = textures if isinstance(textures, list) else load_textures(textures)
    rng = np.random.default_rng(seed)
    if layout == "auto":
        layout = LAYOUTS[int(rng.integers(2))]
    builder = _SceneBuilder(rng, texs, repeat, periodic)
    spec = _build_indoor(builder) if layout == "indoor" else _build_outdoor(builder)
    K = _intrinsics(rng, image_size, fov_deg)
    Ks = [K if shared_intrinsics else _intrinsics(rng, image_size, fov_deg) for _ in range(num_views)]
    cameras = _place_cameras(builder, spec, num_views, max_rotation_deg, Ks, image_size)
    images, depths = [], []
    for cam in cameras:
        color, depth = render_view(builder.quads, cam)
        images.append(photometric(color, rng, photometric_strength))
        depths.append(depth)
    return Scene(images, depths, cameras, layout, seed, builder.quads)


def write_scene(scene: Scene, out_dir: str | os.PathLike) -> Path:
    """Write `OUT/images/<name>.png`, `OUT/cameras.txt` (name fx fy cx cy R(9, world-to-camera, row-major)
    t(3) width height) and `OUT/pairs_with_gt.txt` (every pair i < j, T_0to1 from camera i to j)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output path exists and is not a folder: {out}")
    (out / "images").mkdir(parents=True, exist_ok=True)
    for cam, img in zip(scene.cameras, scene.images, strict=True):
        with atomic_write(out / "images" / cam.name) as tmp:
            if not cv2.imwrite(str(tmp), img):
                raise InputError(f"cannot write image {out / 'images' / cam.name}")
    write_cameras(out / "cameras.txt", scene.cameras)
    pairs = [PairGT(a.name, b.name, 0, 0, a.K, b.K, scene.relative_pose(i, j))
             for i, a in enumerate(scene.cameras) for j, b in enumerate(scene.cameras) if i < j]
    if pairs:
        write_pairs(out / "pairs_with_gt.txt", pairs)
    return out
