"""A textured 3D room of planar quads, rendered with a pinhole camera by ray casting.

World frame: x right, y forward, z up, metres; the room spans ``[0, X] x [0, Y] x [0, Z]``.
Each :class:`Quad` is ``origin + s·u + t·v`` for ``s, t`` in [0, 1] (``u`` ⟂ ``v``) with its
own procedural texture. Rendering casts one ray per pixel centre (OpenCV convention),
intersects it with every quad that may be in view (a numba kernel, one pass over the pixels
that keeps the nearest hit: :func:`_nearest_hits`; its brute-force definition, all quads against
all rays in numpy, is :func:`toolkit.reference.ray_quad_hits_dense`) and samples the textures,
packed in one atlas, with a single bilinear ``cv2.remap``.

Lighting: uniform by default (the texture is the radiance; the simulator scales it by its
``illumination``). :meth:`Room.light` bakes a :class:`Lamp` instead: direct light with cast
shadows plus the room's indirect light, per texel, so the textures hold radiance in units of
full light's white (``illumination`` 1) and rendering costs the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

TEXELS_PER_M = 160.0  # ~1.5 texels per pixel at 2 m for fx = 200 px
LIGHT_SAMPLES_PER_M = 40.0  # light-map resolution (2.5 cm: shadows a little soft, as a bulb's)


@dataclass(frozen=True)
class Quad:
    origin: np.ndarray  # [3] world
    u: np.ndarray  # [3] edge along the texture's x (length = width in m)
    v: np.ndarray  # [3] edge along the texture's y
    texture: np.ndarray  # [h, w] float32 in [0, 1]
    name: str = ""

    def point(self, s: float, t: float) -> np.ndarray:
        return self.origin + s * self.u + t * self.v


@dataclass(frozen=True)
class Lamp:
    """A shaded lamp: ``flux_lm`` lumens from a point at ``position``, spread evenly into a cone
    of ``half_angle_deg`` about ``direction`` (the shade's opening; the edge softened over 5°),
    none outside it. Its intensity in the cone is ``flux / (2π(1 - cos half_angle))`` candela."""

    position: np.ndarray  # [3] world, metres
    direction: np.ndarray  # [3] the shade's axis (normalised here)
    flux_lm: float = 800.0
    half_angle_deg: float = 40.0

    def intensity_cd(self, to_points: np.ndarray) -> np.ndarray:
        """Candela towards each unit direction ``to_points`` [N, 3] (lamp → point)."""
        axis = self.direction / np.linalg.norm(self.direction)
        half = np.radians(self.half_angle_deg)
        solid_angle = 2 * np.pi * (1 - np.cos(half))
        off_axis = np.arccos(np.clip(to_points @ axis, -1.0, 1.0))
        edge = np.clip((half + np.radians(2.5) - off_axis) / np.radians(5.0), 0.0, 1.0)
        return self.flux_lm / solid_angle * edge * edge * (3 - 2 * edge)  # smoothstep


@dataclass(frozen=True)
class Marker:
    """A fiducial: a white dot at ``position`` on a black square (for geometry tests)."""

    position: np.ndarray
    quad: str


def procedural_texture(h: int, w: int, rng: np.random.Generator, *, poster: bool = False
                       ) -> np.ndarray:
    """Rich, non-repeating texture: multi-scale noise plus random shapes, strokes and text-like
    marks, so SIFT finds distinctive features and edges run in every direction."""
    # smooth multi-octave noise as a base
    img = np.zeros((h, w), np.float32)
    for octave, amp in ((4, 0.5), (12, 0.25), (32, 0.08)):
        small = rng.random((max(2, h * octave // 512), max(2, w * octave // 512))).astype(np.float32)
        img += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    base = float(rng.uniform(0.35, 0.65))
    img = (img - img.mean()) / max(float(np.ptp(img)), 1e-6) * 0.3 + base
    area = h * w
    # many small, distinctive blobs and corners (what SIFT and COLMAP need) and a few large
    # shapes; long strokes are rarer (they make many events and few features)
    n_shapes = int(area / (600 if poster else 800)) + 6
    for _ in range(n_shapes):
        kind = rng.choice(5, p=[0.3, 0.3, 0.08, 0.24, 0.08])
        c = float(rng.uniform(0.05, 0.95))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        large = rng.random() < 0.1
        size = int(rng.integers(5, max(7, min(h, w) // (4 if large else 14))))
        if kind == 0:
            cv2.rectangle(img, (x, y), (x + size, y + int(size * rng.uniform(0.3, 1.5))), c, -1)
        elif kind == 1:
            cv2.circle(img, (x, y), size // 2, c, -1, lineType=cv2.LINE_AA)
        elif kind == 2:
            x2, y2 = x + int(rng.integers(-3 * size, 3 * size)), y + int(rng.integers(-3 * size, 3 * size))
            cv2.line(img, (x, y), (x2, y2), c, int(rng.integers(1, 4)), lineType=cv2.LINE_AA)
        elif kind == 3:
            pts = (np.array([x, y]) + rng.integers(-size, size, (int(rng.integers(3, 7)), 2)))
            cv2.fillPoly(img, [pts.astype(np.int32)], c, lineType=cv2.LINE_AA)
        else:
            cv2.ellipse(img, (x, y), (size, max(2, size // 2)), float(rng.uniform(0, 180)), 0, 360,
                        c, int(rng.integers(1, 3)), lineType=cv2.LINE_AA)
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    return np.clip(img, 0.0, 1.0)


def _quad(origin: list[float], u: list[float], v: list[float], rng: np.random.Generator,
          name: str, poster: bool = False) -> Quad:
    o, uu, vv = (np.asarray(a, np.float64) for a in (origin, u, v))
    w = max(8, int(np.linalg.norm(uu) * TEXELS_PER_M))
    h = max(8, int(np.linalg.norm(vv) * TEXELS_PER_M))
    return Quad(o, uu, vv, procedural_texture(h, w, rng, poster=poster), name)


def _put_marker(q: Quad, s: float, t: float, radius_m: float = 0.05) -> Marker:
    """Paint a black square with a white centre dot on the quad's texture at (s, t)."""
    h, w = q.texture.shape
    cx, cy = s * (w - 1), t * (h - 1)
    r = radius_m * TEXELS_PER_M
    cv2.rectangle(q.texture, (int(cx - 2.2 * r), int(cy - 2.2 * r)),
                  (int(cx + 2.2 * r), int(cy + 2.2 * r)), 0.0, -1)
    shift = 4  # sub-texel accurate centre
    cv2.circle(q.texture, (int(round(cx * 16)), int(round(cy * 16))), int(round(r * 16)), 1.0, -1,
               lineType=cv2.LINE_AA, shift=shift)
    return Marker(q.point(s, t), q.name)


BOARD_TEXELS_PER_SQUARE = 40


def checkerboard_quad(center: np.ndarray, right: np.ndarray, down: np.ndarray,
                      corners: tuple[int, int], square_m: float) -> Quad:
    """A printed checkerboard of ``corners`` = (columns, rows) inner corners, squares of
    ``square_m``, on a white margin of one square, centred at ``center`` with its columns along
    ``right`` and rows along ``down`` (unit vectors). Its inner corners in the world are
    :func:`board_corners`. Black 0.05, white 0.95 (printed paper)."""
    cols, rows = corners
    nx, ny = cols + 3, rows + 3  # squares across, margin included
    px = BOARD_TEXELS_PER_SQUARE
    tex = np.full((ny * px, nx * px), 0.95, np.float32)
    for j in range(rows + 1):
        for i in range(cols + 1):
            if (i + j) % 2 == 0:
                tex[(j + 1) * px:(j + 2) * px, (i + 1) * px:(i + 2) * px] = 0.05
    u, v = right * nx * square_m, down * ny * square_m
    return Quad(center - u / 2 - v / 2, u, v, tex, "board")


def board_corners(quad: Quad, corners: tuple[int, int]) -> np.ndarray:
    """The inner corners of :func:`checkerboard_quad`'s board in the world, [rows·cols, 3], row
    by row (OpenCV's order for a board seen upright)."""
    cols, rows = corners
    nx, ny = cols + 3, rows + 3
    s = (np.arange(cols) + 2) / nx
    t = (np.arange(rows) + 2) / ny
    ss, tt = np.meshgrid(s, t)
    return quad.origin + ss.reshape(-1, 1) * quad.u + tt.reshape(-1, 1) * quad.v


class Room:
    """Walls, floor, ceiling, boxes and posters with procedural textures."""

    def __init__(self, size: tuple[float, float, float] = (6.0, 5.0, 3.0), seed: int = 0,
                 num_boxes: int = 3, num_posters: int = 4, extra: tuple[Quad, ...] = ()) -> None:
        rng = np.random.default_rng(seed)
        X, Y, Z = size
        self.size = size
        q: list[Quad] = [
            _quad([0, 0, 0], [X, 0, 0], [0, Y, 0], rng, "floor"),
            _quad([0, Y, Z], [X, 0, 0], [0, -Y, 0], rng, "ceiling"),
            _quad([0, Y, Z], [X, 0, 0], [0, 0, -Z], rng, "wall_north"),  # y = Y, faces -y
            _quad([X, 0, Z], [-X, 0, 0], [0, 0, -Z], rng, "wall_south"),
            _quad([0, 0, Z], [0, Y, 0], [0, 0, -Z], rng, "wall_west"),
            _quad([X, Y, Z], [0, -Y, 0], [0, 0, -Z], rng, "wall_east"),
        ]
        walls = q[2:6]
        for i in range(num_posters):  # posters 1 cm in front of the walls
            wall = walls[i % 4]
            n = np.cross(wall.u, wall.v)
            n /= np.linalg.norm(n)
            if np.dot(n, np.array([X, Y, Z]) / 2 - wall.point(0.5, 0.5)) < 0:
                n = -n  # towards the room's inside
            # posters stay left of s = 0.7, clear of the fiducial markers (s >= 0.75)
            s0, t0 = rng.uniform(0.1, 0.45), rng.uniform(0.15, 0.45)
            ws, hs = rng.uniform(0.12, 0.25), rng.uniform(0.2, 0.35)
            o = wall.point(s0, t0) + 0.01 * n
            q.append(_quad(list(o), list(wall.u * ws), list(wall.v * hs), rng, f"poster{i}", poster=True))
        for i in range(num_boxes):
            bw, bd, bh = rng.uniform(0.4, 0.9, 3)
            x0 = rng.uniform(0.3, X - bw - 0.3)
            y0 = rng.choice([rng.uniform(0.2, 0.8), rng.uniform(Y - bd - 0.8, Y - bd - 0.2)])
            p = np.array([x0, y0, 0.0])
            top = [p[0], p[1] + bd, bh]
            q += [
                _quad(top, [bw, 0, 0], [0, -bd, 0], rng, f"box{i}_top"),
                _quad([p[0], p[1], bh], [bw, 0, 0], [0, 0, -bh], rng, f"box{i}_south"),
                _quad([p[0] + bw, p[1] + bd, bh], [-bw, 0, 0], [0, 0, -bh], rng, f"box{i}_north"),
                _quad([p[0], p[1] + bd, bh], [0, -bd, 0], [0, 0, -bh], rng, f"box{i}_west"),
                _quad([p[0] + bw, p[1], bh], [0, bd, 0], [0, 0, -bh], rng, f"box{i}_east"),
            ]
        # fiducial markers on the walls (known 3D points for tests)
        self.markers = [_put_marker(w, s, t) for w, (s, t) in
                        zip(walls, [(0.8, 0.2), (0.85, 0.25), (0.75, 0.3), (0.9, 0.2)], strict=True)]
        self.quads = q + list(extra)  # ``extra``: a checkerboard, say (after the seeded draws)
        self.lux: list[np.ndarray] = []  # per-quad illuminance maps once a lamp lights the room
        self._build_atlas()

    def areas(self) -> np.ndarray:
        """Each quad's area, m²."""
        return np.array([np.linalg.norm(np.cross(qd.u, qd.v)) for qd in self.quads])

    def mean_albedo(self) -> float:
        """The room's reflectance averaged over its surfaces' area."""
        area = self.areas()
        return float(np.dot(area, [qd.texture.mean() for qd in self.quads]) / area.sum())

    def place_lamp(self, rng: np.random.Generator, flux_lm: float, half_angle_deg: float
                   ) -> Lamp:
        """A reading lamp by a random wall: 1.8 m up, 0.4 m out, somewhere along its middle
        half, its shade aimed 1.5 m into the room at 0.4 m height."""
        X, Y, _ = self.size
        wall = int(rng.integers(4))
        along = float(rng.uniform(0.25, 0.75))
        # (point at the wall, inward normal) for north, south, west, east
        base, inward = [(np.array([along * X, Y, 0]), np.array([0, -1.0, 0])),
                        (np.array([along * X, 0, 0]), np.array([0, 1.0, 0])),
                        (np.array([0, along * Y, 0]), np.array([1.0, 0, 0])),
                        (np.array([X, along * Y, 0]), np.array([-1.0, 0, 0]))][wall]
        pos = base + 0.4 * inward + [0, 0, 1.8]
        target = base + 1.5 * inward + [0, 0, 0.4]
        return Lamp(pos, target - pos, flux_lm, half_angle_deg)

    def light(self, lamp: Lamp, full_light_lux: float = 300.0) -> float:
        """Light the room by ``lamp`` alone: each texel's radiance becomes albedo × illuminance /
        ``full_light_lux`` (so 1 is white under full light). Illuminance = the lamp's direct
        light (its cone, cosine and inverse square, zero where a surface shadows the texel)
        + the indirect light of an integrating room, ``Φ ρ / (A (1 - ρ))`` (ρ the mean albedo,
        A the surface area: the lamp's flux reflected until absorbed, spread evenly; the
        standard estimate of a closed room's inter-reflections). Returns the indirect lux;
        keeps each quad's illuminance map in ``self.lux`` (lux, at the light-map resolution)."""
        areas = self.areas()
        rho = self.mean_albedo()
        indirect = lamp.flux_lm * rho / (areas.sum() * (1 - rho))
        self.lux = []
        lit: list[np.ndarray] = []
        for i, qd in enumerate(self.quads):
            h, w = qd.texture.shape
            lh = max(2, int(np.linalg.norm(qd.v) * LIGHT_SAMPLES_PER_M))
            lw = max(2, int(np.linalg.norm(qd.u) * LIGHT_SAMPLES_PER_M))
            ss, tt = np.meshgrid((np.arange(lw) + 0.5) / lw, (np.arange(lh) + 0.5) / lh)
            pts = qd.origin + ss.reshape(-1, 1) * qd.u + tt.reshape(-1, 1) * qd.v
            to_lamp = lamp.position - pts
            dist = np.linalg.norm(to_lamp, axis=1)
            ldir = to_lamp / dist[:, None]
            normal = np.cross(qd.u, qd.v)
            cos_in = np.abs(ldir @ (normal / np.linalg.norm(normal)))
            direct = lamp.intensity_cd(-ldir) * cos_in / dist ** 2
            direct[self._shadowed(pts, lamp.position, skip=i)] = 0.0
            lux = (direct + indirect).reshape(lh, lw)
            self.lux.append(lux)
            lit.append(qd.texture * cv2.resize(lux.astype(np.float32), (w, h),
                                               interpolation=cv2.INTER_LINEAR) / full_light_lux)
        self._build_atlas(lit)
        return float(indirect)

    def _shadowed(self, pts: np.ndarray, light: np.ndarray, skip: int) -> np.ndarray:
        """Whether any quad but ``skip`` crosses the segment from each point [N, 3] to ``light``."""
        seg = light - pts  # [N, 3]
        hit = np.zeros(len(pts), bool)
        for j, qd in enumerate(self.quads):
            if j == skip:
                continue
            n = np.cross(qd.u, qd.v)
            den = seg @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                tau = ((qd.origin - pts) @ n) / den
                x = pts + tau[:, None] * seg - qd.origin
                s = x @ qd.u / (qd.u @ qd.u)
                t = x @ qd.v / (qd.v @ qd.v)
            hit |= (tau > 1e-4) & (tau < 1 - 1e-4) & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
        return hit

    def _build_atlas(self, textures: list[np.ndarray] | None = None) -> None:
        """Pack ``textures`` (default: the quads' albedo) into one atlas for ``render``."""
        tex = textures if textures is not None else [qd.texture for qd in self.quads]
        width = max(t.shape[1] for t in tex) + 2
        offsets = []
        rows = []
        y = 0
        for t in tex:
            h, w = t.shape
            pad = np.zeros((h + 2, width), np.float32)
            pad[1:h + 1, 1:w + 1] = t
            pad[0, 1:w + 1], pad[h + 1, 1:w + 1] = t[0], t[-1]
            pad[:, 0], pad[:, w + 1] = pad[:, 1], pad[:, w]
            rows.append(pad)
            offsets.append((1.0, y + 1.0, w - 1.0, h - 1.0))
            y += h + 2
        self.atlas = np.concatenate(rows, 0)
        if self.atlas.shape[0] >= 32767:
            raise ValueError("texture atlas too tall for cv2.remap; lower TEXELS_PER_M")
        self._offsets = np.asarray(offsets, np.float32)  # x0, y0, sx, sy per quad
        self._origins = np.stack([qd.origin for qd in self.quads])
        self._u = np.stack([qd.u for qd in self.quads])
        self._v = np.stack([qd.v for qd in self.quads])

    def _visible(self, r_cw: np.ndarray, t_cw: np.ndarray, bounds: np.ndarray) -> np.ndarray:
        """Indices of quads that may cover a pixel: a conservative frustum test on their corners
        against ``bounds`` (x min, x max, y min, y max of the rays at z = 1, a pixel's margin
        beyond the outermost centres: :func:`ray_bounds`)."""
        corners = np.stack([self._origins, self._origins + self._u, self._origins + self._v,
                            self._origins + self._u + self._v], 1)  # [Q, 4, 3]
        xc = corners @ r_cw.T + t_cw
        z = xc[..., 2]
        in_front = z > 1e-3
        keep = in_front.any(1)
        all_front = in_front.all(1)
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = xc[..., 0] / z, xc[..., 1] / z
        outside = ((x < bounds[0]).all(1) | (x > bounds[1]).all(1) | (y < bounds[2]).all(1)
                   | (y > bounds[3]).all(1))
        keep &= ~(all_front & outside)
        return np.flatnonzero(keep)

    def render(self, r_cw: np.ndarray, t_cw: np.ndarray, k: np.ndarray, width: int, height: int,
               rays: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Radiance image [H, W] float32 (albedo in [0, 1] unless :meth:`light` lit the room)
        and depth [H, W] for ``cam_from_world``. ``rays`` [3, H·W] (z = 1, row-major): the
        pixels' rays, default the pinhole ``k``'s (:func:`pixel_rays`); a lens's distorted rays
        (:func:`runtime.calibration.distorted_rays`) render its distorted image."""
        if rays is None:
            rays = pixel_rays(k, width, height)
        keep = self._visible(r_cw, t_cw, ray_bounds(rays, k))
        o = self._origins[keep] @ r_cw.T + t_cw  # quad origins in the camera frame [Q, 3]
        u = self._u[keep] @ r_cw.T
        v = self._v[keep] @ r_cw.T
        best, depth, sb, tb = _nearest_hits(rays, o, u, v)  # float32 rays: promoted exactly
        mapx, mapy = _atlas_coords(best, sb, tb, self._offsets[keep])
        mapx, mapy = mapx.reshape(height, width), mapy.reshape(height, width)
        img = cv2.remap(self.atlas, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        hit = np.isfinite(depth).reshape(height, width)
        img = np.where(hit, img, 0.5).astype(np.float32)
        return img, depth.reshape(height, width)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nearest_hits(rays: np.ndarray, o: np.ndarray, u: np.ndarray, v: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For every ray ``r`` (z = 1, columns of ``rays`` [3, N]) the nearest quad ``q`` with
    ``lam·r = o_q + s·u_q + t·v_q``, ``lam > 1e-3``, ``s, t`` in [0, 1] (camera frame): its
    index (0 when none), depth ``lam`` (inf when none), ``s`` and ``t``. Ties keep the lower
    index, as ``argmin`` does."""
    nq, npix = o.shape[0], rays.shape[1]
    n = np.empty((nq, 3))
    no, uo, uu = np.empty(nq), np.empty(nq), np.empty(nq)
    vo, vv = np.empty(nq), np.empty(nq)
    for q in range(nq):
        n[q, 0] = u[q, 1] * v[q, 2] - u[q, 2] * v[q, 1]
        n[q, 1] = u[q, 2] * v[q, 0] - u[q, 0] * v[q, 2]
        n[q, 2] = u[q, 0] * v[q, 1] - u[q, 1] * v[q, 0]
        no[q] = n[q, 0] * o[q, 0] + n[q, 1] * o[q, 1] + n[q, 2] * o[q, 2]
        uo[q] = u[q, 0] * o[q, 0] + u[q, 1] * o[q, 1] + u[q, 2] * o[q, 2]
        vo[q] = v[q, 0] * o[q, 0] + v[q, 1] * o[q, 1] + v[q, 2] * o[q, 2]
        uu[q] = u[q, 0] * u[q, 0] + u[q, 1] * u[q, 1] + u[q, 2] * u[q, 2]
        vv[q] = v[q, 0] * v[q, 0] + v[q, 1] * v[q, 1] + v[q, 2] * v[q, 2]
    best = np.zeros(npix, np.int64)
    depth = np.full(npix, np.inf, np.float32)
    sb = np.zeros(npix)
    tb = np.zeros(npix)
    for j in range(npix):
        rx, ry, rz = rays[0, j], rays[1, j], rays[2, j]
        near = np.inf
        for q in range(nq):
            den = n[q, 0] * rx + n[q, 1] * ry + n[q, 2] * rz
            lam = no[q] / den
            if not (lam > 1e-3 and lam < near):
                continue
            s = (lam * (u[q, 0] * rx + u[q, 1] * ry + u[q, 2] * rz) - uo[q]) / uu[q]
            if not (0.0 <= s <= 1.0):
                continue
            t = (lam * (v[q, 0] * rx + v[q, 1] * ry + v[q, 2] * rz) - vo[q]) / vv[q]
            if not (0.0 <= t <= 1.0):
                continue
            near = lam
            best[j], sb[j], tb[j] = q, s, t
        depth[j] = near
    return best, depth, sb, tb


@numba.njit(cache=True, nogil=True)
def _atlas_coords(best: np.ndarray, s: np.ndarray, t: np.ndarray, offsets: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's position in the texture atlas: its quad's ``x0 + s·sx``, ``y0 + t·sy``
    (``offsets`` [Q, 4] float32: x0, y0, sx, sy), computed in float64 and stored as float32,
    as ``(off[best, 0] + s * off[best, 2]).astype(float32)`` does, without its temporaries (a
    third of a render in numpy)."""
    n = best.shape[0]
    mapx = np.empty(n, np.float32)
    mapy = np.empty(n, np.float32)
    for j in range(n):
        q = best[j]
        mapx[j] = np.float64(offsets[q, 0]) + s[j] * np.float64(offsets[q, 2])
        mapy[j] = np.float64(offsets[q, 1]) + t[j] * np.float64(offsets[q, 3])
    return mapx, mapy


def pixel_rays(k: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame rays (z = 1) through every pixel centre, [3, H*W] float32."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    return (np.linalg.inv(k) @ pix).astype(np.float32)


def ray_bounds(rays: np.ndarray, k: np.ndarray) -> np.ndarray:
    """The rays' extent at z = 1 (x min, x max, y min, y max), widened by one pixel of ``k``
    each side: the view the frustum test of :meth:`Room.render` keeps quads in."""
    mx, my = 1.0 / k[0, 0], 1.0 / k[1, 1]
    return np.array([rays[0].min() - mx, rays[0].max() + mx, rays[1].min() - my,
                     rays[1].max() + my])
