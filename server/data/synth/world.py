"""World geometry: textured rectangles (planes) for an outdoor city block and an indoor room.

World frame: right-handed, metres, **z up**, ground at z = 0. A plane is
``origin + u * eu + v * ev`` for u in [0, width], v in [0, height]; texture pixel
(col, row) = (u / texel, v / texel). ``normal = eu x ev`` is the lit side.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import cv2
import numpy as np

from . import paint
from . import textures as tx

default_conf = {
    "block": {"half_x": 16.0, "half_y": 12.0, "road_width": 7.0, "pavement": 2.5, "corner_radius": 4.0,
              "height_range": (7.0, 17.0), "buildings_per_side": (2, 4), "furniture": 6},
    "room": {"size": (8.0, 6.0, 3.0), "furniture": 4},
}


@dataclass
class Plane:
    """A textured rectangle. ``tiling`` wraps texture coordinates (for long repeating surfaces)."""

    origin: np.ndarray
    eu: np.ndarray
    ev: np.ndarray
    width: float
    height: float
    texel: float
    mips: list[np.ndarray]
    aux_mips: list[np.ndarray] | None = None
    kind: str = "facade"  # facade | ground | box | ceiling | wall | construction
    casts_shadow: bool = True
    tag: str = ""  # construction planes: name used by conditions["construction"]

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.eu, self.ev)

    def corners(self) -> np.ndarray:
        o, a, b = self.origin, self.eu * self.width, self.ev * self.height
        return np.stack([o, o + a, o + a + b, o + b])


@dataclass
class World:
    name: str
    kind: str  # outdoor | indoor
    planes: list[Plane]
    path: dict = field(default_factory=dict)  # trajectory reference path parameters
    bounds: tuple[float, float, float, float] = (0, 0, 0, 0)


def scene_rng(seed: int, name: str, *extra: int) -> np.random.Generator:
    """Seeded generator per (seed, scene name, ...); crc32 keeps it stable across processes."""
    return np.random.default_rng([int(seed), zlib.crc32(name.encode()), *[int(e) for e in extra]])


def make_plane(origin, eu, ev, width, height, albedo, texel, aux=None, mirror=False, **kw) -> Plane:
    """Plane with mip pyramids built from uint8 textures.

    mirror=True flips the texture left-right: seen from the side ``eu x ev`` points to, eu runs
    right-to-left, so drawn text would read mirrored otherwise."""
    if mirror:
        albedo = np.ascontiguousarray(albedo[:, ::-1])
        aux = np.ascontiguousarray(aux[:, ::-1]) if aux is not None else None
    return Plane(np.asarray(origin, float), np.asarray(eu, float), np.asarray(ev, float), float(width),
                 float(height), float(texel), tx.build_mips(albedo),
                 tx.build_mips(aux) if aux is not None else None, **kw)


def facade_plane(p0, p1, height, rng, kind="facade", tag="", texel=None) -> Plane:
    """Vertical facade from ground point p0 to p1 (lit side = left of p0->p1 when viewed from above).

    Texture row 0 is the top of the facade: ev points down (-z), origin at the top of p0.
    """
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    width = float(np.linalg.norm(d))
    eu = np.array([d[0], d[1], 0.0]) / width
    ev = np.array([0.0, 0.0, -1.0])
    conf = {"texel_m": texel} if texel else None
    alb, aux, t = tx.facade_texture(rng, width, height, conf)
    origin = np.array([p0[0], p0[1], height])
    pl = make_plane(origin, eu, ev, width, height, alb, t, aux, mirror=True, kind=kind, tag=tag)
    # normal = eu x ev must face the street (left side); flip eu direction if needed
    return pl


def box_planes(center, size, yaw, rng, base=None, kind="box", tag="") -> list[Plane]:
    """Axis box (4 sides + top) standing on the ground; top faces up so snow collects on it."""
    cx, cy = center
    sx, sy, sz = size
    c, s = np.cos(yaw), np.sin(yaw)
    ax, ay = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    base = base or paint.VIVID[int(rng.integers(len(paint.VIVID)))]
    ctr = np.array([cx, cy, 0.0])
    corners = [ctr - ax * sx / 2 - ay * sy / 2, ctr + ax * sx / 2 - ay * sy / 2,
               ctr + ax * sx / 2 + ay * sy / 2, ctr - ax * sx / 2 + ay * sy / 2]
    planes = []
    for i in range(4):
        a, b = corners[(i + 1) % 4], corners[i]  # clockwise edges: normal (left) points outward
        d = b - a
        w = float(np.linalg.norm(d))
        eu = d / w
        origin = a + np.array([0, 0, sz])
        alb = tx.box_texture(rng, w, sz, base)
        # outward normal: eu x ev with ev=-z gives outward for counter-clockwise corners
        planes.append(make_plane(origin, eu, [0, 0, -1.0], w, sz, alb, 0.03, mirror=True, kind=kind, tag=tag))
    top = tx.box_texture(rng, sx, sy, base)
    planes.append(make_plane(corners[0] + np.array([0, 0, sz]), ax, ay, sx, sy, top, 0.03, kind=kind, tag=tag))
    return planes


def _rounded_rect(hx: float, hy: float, r: float, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Point and unit tangent on a counter-clockwise rounded rectangle, by arc length s (wraps)."""
    segs = []  # (kind, length, data)
    lx, ly = 2 * (hx - r), 2 * (hy - r)
    arc = np.pi * r / 2
    L = 2 * lx + 2 * ly + 4 * arc
    s = np.mod(s, L)
    P = np.zeros((len(s), 2))
    T = np.zeros((len(s), 2))
    # start at (hx, -hy + r) going +y
    pieces = [
        ("line", ly, np.array([hx, -hy + r]), np.array([0, 1.0])),
        ("arc", arc, np.array([hx - r, hy - r]), 0.0),
        ("line", lx, np.array([hx - r, hy]), np.array([-1.0, 0])),
        ("arc", arc, np.array([-hx + r, hy - r]), np.pi / 2),
        ("line", ly, np.array([-hx, hy - r]), np.array([0, -1.0])),
        ("arc", arc, np.array([-hx + r, -hy + r]), np.pi),
        ("line", lx, np.array([-hx + r, -hy]), np.array([1.0, 0])),
        ("arc", arc, np.array([hx - r, -hy + r]), 1.5 * np.pi),
    ]
    acc = 0.0
    for kind, ln, a, b in pieces:
        m = (s >= acc) & (s < acc + ln + 1e-12)
        u = s[m] - acc
        if kind == "line":
            P[m] = a + u[:, None] * b
            T[m] = b
        else:
            th = b + u / r
            P[m] = a + r * np.stack([np.cos(th), np.sin(th)], 1)
            T[m] = np.stack([-np.sin(th), np.cos(th)], 1)
        acc += ln
    del segs
    return P, T


def loop_length(hx: float, hy: float, r: float) -> float:
    return 4 * (hx - r) + 4 * (hy - r) + 2 * np.pi * r


def build_block(name: str, seed: int, conf: dict | None = None) -> World:
    """Outdoor city block: a rounded-rectangle road loop between an inner block of buildings
    (facing out) and an outer ring (facing in); tiled pavement, road markings, street furniture,
    and optional construction elements (tags ``billboard``, ``scaffold_panel``, ``rebuilt_corners``)."""
    c = {**default_conf["block"], **(conf or {})}
    rng = scene_rng(seed, name)
    hx, hy, rw, pv, rad = c["half_x"], c["half_y"], c["road_width"], c["pavement"], c["corner_radius"]
    ix, iy = hx - rw / 2 - pv, hy - rw / 2 - pv  # inner facades
    ox, oy = hx + rw / 2 + pv, hy + rw / 2 + pv  # outer facades
    planes: list[Plane] = []

    def split(a, b, n):
        cuts = np.sort(rng.uniform(0.2, 0.8, n - 1)) if n > 1 else np.array([])
        pts = [0.0, *cuts.tolist(), 1.0]
        return [(a + (b - a) * pts[i], a + (b - a) * pts[i + 1]) for i in range(n)]

    def ring(hxr, hyr, inward: bool):
        # corners counter-clockwise; inner ring facing outwards needs clockwise edge order for normal
        cs = [np.array(p) for p in [(hxr, -hyr), (hxr, hyr), (-hxr, hyr), (-hxr, -hyr)]]
        if not inward:
            cs = cs[::-1]
        for i in range(4):
            a, b = cs[i], cs[(i + 1) % 4]
            n = int(rng.integers(c["buildings_per_side"][0], c["buildings_per_side"][1] + 1))
            for p0, p1 in split(a, b, n):
                h = float(rng.uniform(*c["height_range"]))
                planes.append(facade_plane(p0, p1, h, rng))

    ring(ox, oy, inward=True)   # outer ring, ccw edges -> normal = left = inward
    ring(ix, iy, inward=False)  # inner block, cw edges -> normal points outward

    def road_mask(X, Y):
        ax, ay = np.abs(X), np.abs(Y)
        outer = (ax < hx + rw / 2) & (ay < hy + rw / 2)
        inner = (ax < hx - rw / 2) & (ay < hy - rw / 2)
        return outer & ~inner

    def lanes(img, to_px, r):
        # dashed centre line, edge lines, crosswalks near corners
        for s in np.arange(0, loop_length(hx, hy, rad), 3.0):
            P, T = _rounded_rect(hx, hy, rad, np.array([s, s + 1.5]))
            cv2.line(img, to_px(*P[0]), to_px(*P[1]), (240, 240, 235), 3, cv2.LINE_AA)
        for sign in (-1, 1):
            cv2.rectangle(img, to_px(-(hx + sign * (rw / 2 - 0.3)), -(hy + sign * (rw / 2 - 0.3))),
                          to_px(hx + sign * (rw / 2 - 0.3), hy + sign * (rw / 2 - 0.3)), (230, 230, 230), 2)
        for sx in (-1, 1):
            for sy_ in (-1, 1):
                # zebra crossing across the road just after each corner (along x)
                x0 = sx * (hx - rad - 2.0)
                for k in range(6):
                    xa = x0 - sx * k * 0.6
                    cv2.rectangle(img, to_px(xa, sy_ * (hy - rw / 2)), to_px(xa - sx * 0.35, sy_ * (hy + rw / 2)),
                                  (235, 235, 230), -1)
        for _ in range(8):  # painted arrows
            s = r.uniform(0, loop_length(hx, hy, rad))
            P, T = _rounded_rect(hx, hy, rad, np.array([s]))
            p, t = P[0] + np.array([-T[0][1], T[0][0]]) * 1.7, T[0]
            cv2.arrowedLine(img, to_px(*p), to_px(*(p + 2.0 * t)), (235, 235, 225), 5, cv2.LINE_AA, 0, 0.3)

    ext = (-ox - 0.5, -oy - 0.5, ox + 0.5, oy + 0.5)
    galb, gt = tx.ground_texture(rng, ext, road_mask, lanes)
    # seen from above, +y runs up the image: row 0 at ymax (ev = -y) keeps road text readable
    planes.append(make_plane([ext[0], ext[3], 0.0], [1.0, 0, 0], [0, -1.0, 0], ext[2] - ext[0], ext[3] - ext[1],
                             np.ascontiguousarray(galb[::-1]), gt, kind="ground", casts_shadow=False))
    # street furniture on the pavement: kiosks, planters, bus shelter boxes
    for _ in range(c["furniture"]):
        side = int(rng.integers(4))
        along = rng.uniform(-0.7, 0.7)
        off = rng.choice([ix + pv * 0.45, ox - pv * 0.45])
        if side in (0, 2):
            pos = (off * (1 if side == 0 else -1), along * hy)
        else:
            pos = (along * hx, off * (1 if side == 1 else -1))
        size = (rng.uniform(0.6, 1.4), rng.uniform(0.6, 1.4), rng.uniform(0.5, 2.2))
        planes += box_planes(pos, size, float(rng.uniform(0, np.pi)), rng)
    # construction elements (off unless a scan's conditions name them)
    planes.append(_billboard(rng, (ox - 0.25, -0.3 * hy), (ox - 0.25, 0.3 * hy), 3.0, 6.0, "billboard"))
    planes.append(_billboard(rng, (-ix - 0.2, -0.35 * iy), (-ix - 0.2, 0.35 * iy), 0.2, 5.0, "scaffold_panel"))
    planes += _rebuilt_corners(scene_rng(seed, name, 97), ox, oy)
    return World(name, "outdoor", planes, {"type": "loop", "half_x": hx, "half_y": hy, "corner_radius": rad,
                                           "road_width": rw}, ext)


def _rebuilt_corners(rng, ox: float, oy: float) -> list[Plane]:
    """Construction ``rebuilt_corners``: two opposite corners of the outer ring rebuilt, new buildings in
    front of the old facades along the northern 90 % of the east side and the eastern 70 % of the north
    side, and the same turned by 180° about the centre (the south-west corner). A part of the loop changed,
    the rest as it was: the kind of change that makes an APR fail on some frames only (docs/results.md, "A
    probe for issue 14's catastrophic condition"). Its own generator, so the world's other planes do not
    change with it."""
    corner = (ox - 0.3, oy - 0.3)
    sides = [((ox - 0.3, 0.1 * oy), corner), (corner, (0.3 * ox, oy - 0.3))]  # left of p0->p1 faces the road
    sides += [((-a[0], -a[1]), (-b[0], -b[1])) for a, b in sides]  # the same, point-symmetric
    planes = []
    for p0, p1 in sides:
        mid = np.add(p0, p1) / 2 + rng.uniform(-0.15, 0.15) * np.subtract(p1, p0)
        for a, b in ((p0, mid), (mid, p1)):
            planes.append(facade_plane(a, b, float(rng.uniform(10.0, 20.0)), rng, kind="construction",
                                       tag="rebuilt_corners"))
    return planes


def _billboard(rng, p0, p1, z0, h, tag) -> Plane:
    """A large poster panel in front of a facade (construction: added / removed between scans)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    w = float(np.linalg.norm(d))
    t = 0.03
    W, H = int(w / t), int(h / t)
    img = np.ascontiguousarray(tx.box_texture(rng, w, h, (200, 200, 200), t))
    for _ in range(3):
        x0 = int(rng.integers(0, W // 2))
        y0 = int(rng.integers(0, H // 2))
        paint.draw_poster(img, rng, x0, y0, x0 + W // 2, y0 + H // 2)
    paint.draw_graffiti(img, rng, 0, 0, W - 1, H - 1)
    return make_plane([p0[0], p0[1], z0 + h], [d[0] / w, d[1] / w, 0], [0, 0, -1.0], w, h, img, t,
                      mirror=True, kind="construction", tag=tag)


def build_room(name: str, seed: int, conf: dict | None = None) -> World:
    """Indoor room: 4 walls (posters, shelves, whiteboards, doors), wooden floor, panelled ceiling
    with emissive lamps, a few pieces of furniture; construction tag ``new_panel``."""
    c = {**default_conf["room"], **(conf or {})}
    rng = scene_rng(seed, name)
    sx, sy, sz = c["size"]
    hx, hy = sx / 2, sy / 2
    planes: list[Plane] = []
    cs = [np.array(p) for p in [(hx, -hy), (hx, hy), (-hx, hy), (-hx, -hy)]]
    for i in range(4):  # ccw edges, normal = left = inward
        a, b = cs[i], cs[(i + 1) % 4]
        d = b - a
        w = float(np.linalg.norm(d))
        alb, aux, t = tx.room_wall_texture(rng, w, sz)
        planes.append(make_plane([a[0], a[1], sz], [d[0] / w, d[1] / w, 0], [0, 0, -1.0], w, sz, alb, t, aux,
                                 mirror=True, kind="wall", casts_shadow=False))
    falb, faux, ft = tx.floor_texture(rng, sx, sy)
    planes.append(make_plane([-hx, -hy, 0.0], [1.0, 0, 0], [0, 1.0, 0], sx, sy, falb, ft, faux, kind="ground",
                             casts_shadow=False))
    calb, caux, ct = tx.floor_texture(rng, sx, sy, ceiling=True)
    planes.append(make_plane([-hx, hy, sz], [1.0, 0, 0], [0, -1.0, 0], sx, sy, calb, ct, caux, kind="ceiling",
                             casts_shadow=False))
    for _ in range(c["furniture"]):  # tables / cabinets near the walls
        side = int(rng.integers(4))
        if side in (0, 2):
            pos = ((hx - 0.5) * (1 if side == 0 else -1), rng.uniform(-0.6, 0.6) * hy)
        else:
            pos = (rng.uniform(-0.6, 0.6) * hx, (hy - 0.5) * (1 if side == 1 else -1))
        planes += box_planes(pos, (rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.9), rng.uniform(0.7, 1.1)),
                             float(rng.uniform(0, np.pi)), rng)
    p = _billboard(rng, (hx - 0.03, -0.25 * sy), (hx - 0.03, 0.1 * sy), 0.9, 1.4, "new_panel")
    p.casts_shadow = False
    planes.append(p)
    return World(name, "indoor", planes, {"type": "ellipse", "rx": hx - 1.8, "ry": hy - 1.5}, (-hx, -hy, hx, hy))
