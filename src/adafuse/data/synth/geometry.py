"""Camera, primitives and a bounding-box-limited ray caster with a z-buffer.

Conventions
-----------
World frame: x east, y north (the robot's main driving direction), z up, metres; the ground is
z = 0. Camera frame (OpenCV): x right, y down, z forward. Camera rays have a camera-frame z
component of exactly 1, so the ray parameter ``t`` of a hit *is* the depth a range camera
reports (distance along the optical axis, not the Euclidean range).

Each primitive is ray-cast only inside the image rectangle its projected 3D bounding box covers,
which keeps the cost of a small, far person proportional to its pixels, not to the image.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

NEAR_PLANE_M = 0.05

# Camera axes expressed in the world frame for a robot heading north with a level camera:
# camera x -> world +x, camera y (down) -> world -z, camera z (forward) -> world +y.
_CAMERA_TO_WORLD_LEVEL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; (cx, cy) is the principal point, pixel centres at +0.5."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def kinect_like(cls, width: int, height: int) -> Intrinsics:
        """Kinect v1-like colour intrinsics (fx = fy = 525 at 640x480), scaled to the size."""
        scale = width / 640.0
        return cls(width, height, 525.0 * scale, 525.0 * scale, width / 2.0, height / 2.0)

    @classmethod
    def kinect_portrait(cls, width: int, height: int) -> Intrinsics:
        """The same camera mounted vertically, its image turned upright: fx = fy = 525 at
        480x640 (portrait), scaled with the height (the sensor's long side)."""
        scale = height / 640.0
        return cls(width, height, 525.0 * scale, 525.0 * scale, width / 2.0, height / 2.0)


def camera_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world rotation for a robot heading ``yaw`` (radians, 0 = north, positive = left).

    ``pitch`` tilts the camera up (positive) about its x axis and ``roll`` turns it about its
    optical axis; both are small shake angles.
    """
    return rotation_z(yaw) @ _CAMERA_TO_WORLD_LEVEL @ rotation_x(pitch) @ rotation_z(roll)


@dataclass
class RayGrid:
    """Camera-frame ray directions (z = 1) on an image padded by ``margin`` pixels per side.

    The padding lets people who are cut by the image border still be measured whole (their
    amodal extent), which the truncation flag of the ground truth needs.
    """

    intrinsics: Intrinsics
    margin_x: int
    margin_y: int
    rays_camera: np.ndarray = field(init=False)  # (Hp, Wp, 3) float32
    ray_length: np.ndarray = field(init=False)  # (H, W) float32, image part only

    def __post_init__(self) -> None:
        k = self.intrinsics
        xs = np.arange(-self.margin_x, k.width + self.margin_x, dtype=np.float32) + 0.5
        ys = np.arange(-self.margin_y, k.height + self.margin_y, dtype=np.float32) + 0.5
        u, v = np.meshgrid((xs - k.cx) / k.fx, (ys - k.cy) / k.fy)
        self.rays_camera = np.stack([u, v, np.ones_like(u)], axis=-1).astype(np.float32)
        win_y, win_x = self.image_window()
        self.ray_length = np.linalg.norm(self.rays_camera[win_y, win_x], axis=-1)

    @property
    def padded_shape(self) -> tuple[int, int]:
        return self.rays_camera.shape[0], self.rays_camera.shape[1]

    def image_window(self) -> tuple[slice, slice]:
        """Slices of the padded grid that are the real image."""
        k = self.intrinsics
        return (
            slice(self.margin_y, self.margin_y + k.height),
            slice(self.margin_x, self.margin_x + k.width),
        )


@dataclass
class Pose:
    """Camera pose: camera-to-world rotation and camera centre in world coordinates."""

    rotation: np.ndarray  # (3, 3)
    position: np.ndarray  # (3,)


# --------------------------------------------------------------------------------------------
# Ray casting kernels. Each loops over a pixel rectangle of the padded grid, builds the world
# ray of every pixel from the camera rotation, intersects it with one primitive and keeps the
# hit when it is nearer than the z-buffer. For people it also stamps an amodal canvas: the
# pixels covered by the whole person, whatever hides it, to measure occlusion and truncation.
# Numba keeps this loop free of the large temporaries numpy would allocate per primitive.
# --------------------------------------------------------------------------------------------


@dataclass
class CastTarget:
    """Everything the kernels write into for one frame (see render.render)."""

    rotation: np.ndarray  # (3, 3) float64 camera-to-world
    origin: np.ndarray  # (3,) float64
    inv_f: np.ndarray  # (4,) float64: 1/fx, 1/fy, cx, cy
    margin: tuple[int, int]  # (margin_x, margin_y) of the padded grid
    depth: np.ndarray  # (H, W) float32
    normal: np.ndarray  # (H, W, 3) float32 unit world normal of the visible surface
    index: np.ndarray  # (H, W) int32 object index, -1 = nothing
    stamp: np.ndarray  # (Hp, Wp) int32 amodal canvas
    amodal: np.ndarray  # (6,) int64: total, in image, x0, y0, x1, y1 (padded coords)


@njit(cache=True, fastmath=True)
def _ray(r, inv_f, mx, my, px, py):
    u = (px - mx + 0.5 - inv_f[2]) * inv_f[0]
    v = (py - my + 0.5 - inv_f[3]) * inv_f[1]
    return (r[0, 0] * u + r[0, 1] * v + r[0, 2],
            r[1, 0] * u + r[1, 1] * v + r[1, 2],
            r[2, 0] * u + r[2, 1] * v + r[2, 2])


@njit(cache=True, fastmath=True)
def _keep(t, px, py, mx, my, depth, index, obj, stamp, stamp_val, amodal, normal, nx, ny, nz):
    if stamp_val >= 0 and stamp[py, px] != stamp_val:
        stamp[py, px] = stamp_val
        amodal[0] += 1
        ix, iy = px - mx, py - my
        if 0 <= ix < depth.shape[1] and 0 <= iy < depth.shape[0]:
            amodal[1] += 1
        amodal[2] = min(amodal[2], px)
        amodal[3] = min(amodal[3], py)
        amodal[4] = max(amodal[4], px + 1)
        amodal[5] = max(amodal[5], py + 1)
    _keep_plain(t, px, py, mx, my, depth, index, obj, normal, nx, ny, nz)


@njit(cache=True, fastmath=True)
def _keep_plain(t, px, py, mx, my, depth, index, obj, normal, nx, ny, nz):
    ix, iy = px - mx, py - my
    if 0 <= ix < depth.shape[1] and 0 <= iy < depth.shape[0] and t < depth[iy, ix]:
        depth[iy, ix] = t
        index[iy, ix] = obj
        normal[iy, ix, 0] = nx
        normal[iy, ix, 1] = ny
        normal[iy, ix, 2] = nz


@njit(cache=True, fastmath=True)
def _cast_ellipsoid(r, o, inv_f, mx, my, box, center, scale, depth, index, obj, stamp,
                    stamp_val, amodal, normal):
    # scale: (3, 3) world -> unit-sphere coordinates (row vector convention: p_unit = p @ scale)
    ox, oy, oz = o[0] - center[0], o[1] - center[1], o[2] - center[2]
    ou0 = ox * scale[0, 0] + oy * scale[1, 0] + oz * scale[2, 0]
    ou1 = ox * scale[0, 1] + oy * scale[1, 1] + oz * scale[2, 1]
    ou2 = ox * scale[0, 2] + oy * scale[1, 2] + oz * scale[2, 2]
    c = ou0 * ou0 + ou1 * ou1 + ou2 * ou2 - 1.0
    if c <= 0.0:
        return
    # Every primitive projects to a convex region, so a row's hits are one run and the rows
    # with hits are contiguous: stop a row at the end of its run and the loop after the last.
    started = False
    for py in range(box[1], box[3]):
        row_hit = False
        for px in range(box[0], box[2]):
            dx, dy, dz = _ray(r, inv_f, mx, my, px, py)
            d0 = dx * scale[0, 0] + dy * scale[1, 0] + dz * scale[2, 0]
            d1 = dx * scale[0, 1] + dy * scale[1, 1] + dz * scale[2, 1]
            d2 = dx * scale[0, 2] + dy * scale[1, 2] + dz * scale[2, 2]
            a = d0 * d0 + d1 * d1 + d2 * d2
            b = ou0 * d0 + ou1 * d1 + ou2 * d2
            disc = b * b - a * c
            t = (-b - np.sqrt(disc)) / a if disc > 0.0 and b < 0.0 else -1.0
            if t > NEAR_PLANE_M:
                row_hit = True
                # Gradient of |p_unit|^2: scale @ p_unit, as a world-space normal.
                p0, p1, p2 = ou0 + t * d0, ou1 + t * d1, ou2 + t * d2
                nx = scale[0, 0] * p0 + scale[0, 1] * p1 + scale[0, 2] * p2
                ny = scale[1, 0] * p0 + scale[1, 1] * p1 + scale[1, 2] * p2
                nz = scale[2, 0] * p0 + scale[2, 1] * p1 + scale[2, 2] * p2
                inv = 1.0 / np.sqrt(nx * nx + ny * ny + nz * nz)
                _keep(t, px, py, mx, my, depth, index, obj, stamp, stamp_val, amodal,
                      normal, nx * inv, ny * inv, nz * inv)
            elif row_hit:
                break
        if row_hit:
            started = True
        elif started:
            break


@njit(cache=True, fastmath=True)
def _cast_cylinder(r, o, inv_f, mx, my, box, cx, cy, radius, z0, z1, depth, index, obj,
                   normal):
    ox, oy = o[0] - cx, o[1] - cy
    c = ox * ox + oy * oy - radius * radius
    started = False
    for py in range(box[1], box[3]):
        row_hit = False
        for px in range(box[0], box[2]):
            dx, dy, dz = _ray(r, inv_f, mx, my, px, py)
            t = np.inf
            top = False
            a = dx * dx + dy * dy
            if c > 0.0 and a > 1e-12:
                b = ox * dx + oy * dy
                disc = b * b - a * c
                if disc > 0.0:
                    ts = (-b - np.sqrt(disc)) / a
                    z = o[2] + ts * dz
                    if ts > NEAR_PLANE_M and z0 <= z <= z1:
                        t = ts
            if o[2] > z1 and dz < 0.0:  # the top, seen from above
                tc = (z1 - o[2]) / dz
                qx, qy = ox + tc * dx, oy + tc * dy
                if tc > NEAR_PLANE_M and qx * qx + qy * qy <= radius * radius and tc < t:
                    t = tc
                    top = True
            if t < np.inf:
                row_hit = True
                if top:
                    _keep_plain(t, px, py, mx, my, depth, index, obj, normal, 0.0, 0.0, 1.0)
                else:
                    _keep_plain(t, px, py, mx, my, depth, index, obj, normal,
                                (ox + t * dx) / radius, (oy + t * dy) / radius, 0.0)
            elif row_hit:
                break
        if row_hit:
            started = True
        elif started:
            break


@njit(cache=True, fastmath=True)
def _slab(o, d, lo, hi):
    """Entry and exit ray parameters of one slab lo <= o + t d <= hi."""
    if abs(d) < 1e-12:
        if lo <= o <= hi:
            return -np.inf, np.inf
        return np.inf, -np.inf
    ta = (lo - o) / d
    tb = (hi - o) / d
    return min(ta, tb), max(ta, tb)


@njit(cache=True, fastmath=True)
def _cast_box(r, o, inv_f, mx, my, box, lo, hi, depth, index, obj, normal):
    started = False
    for py in range(box[1], box[3]):
        row_hit = False
        for px in range(box[0], box[2]):
            dx, dy, dz = _ray(r, inv_f, mx, my, px, py)
            ex, lx = _slab(o[0], dx, lo[0], hi[0])
            ey, ly = _slab(o[1], dy, lo[1], hi[1])
            ez, lz = _slab(o[2], dz, lo[2], hi[2])
            t_enter = max(ex, ey, ez)
            t_exit = min(lx, ly, lz)
            if t_enter <= t_exit and t_enter > NEAR_PLANE_M:
                row_hit = True
                if t_enter == ex:
                    _keep_plain(t_enter, px, py, mx, my, depth, index, obj, normal,
                                -1.0 if dx > 0 else 1.0, 0.0, 0.0)
                elif t_enter == ey:
                    _keep_plain(t_enter, px, py, mx, my, depth, index, obj, normal,
                                0.0, -1.0 if dy > 0 else 1.0, 0.0)
                else:
                    _keep_plain(t_enter, px, py, mx, my, depth, index, obj, normal,
                                0.0, 0.0, -1.0 if dz > 0 else 1.0)
            elif row_hit:
                break
        if row_hit:
            started = True
        elif started:
            break


@njit(cache=True, fastmath=True)
def _cast_rect(r, o, inv_f, mx, my, box, axis, offset, a_axis, b_axis, lo_a, lo_b, hi_a, hi_b,
               depth, index, obj, normal):
    # Only three ray components matter: along the normal axis and the two in-plane axes.
    dist = offset - o[axis]
    n_sign = 1.0 if dist < 0 else -1.0  # two-sided: the normal faces the camera
    nx = n_sign if axis == 0 else 0.0
    ny = n_sign if axis == 1 else 0.0
    nz = n_sign if axis == 2 else 0.0
    for py in range(box[1], box[3]):
        v = (py - my + 0.5 - inv_f[3]) * inv_f[1]
        for px in range(box[0], box[2]):
            u = (px - mx + 0.5 - inv_f[2]) * inv_f[0]
            dn = r[axis, 0] * u + r[axis, 1] * v + r[axis, 2]
            if abs(dn) < 1e-12:
                continue
            t = dist / dn
            if t <= NEAR_PLANE_M:
                continue
            pa = o[a_axis] + t * (r[a_axis, 0] * u + r[a_axis, 1] * v + r[a_axis, 2])
            if pa < lo_a or pa > hi_a:
                continue
            pb = o[b_axis] + t * (r[b_axis, 0] * u + r[b_axis, 1] * v + r[b_axis, 2])
            if lo_b <= pb <= hi_b:
                _keep_plain(t, px, py, mx, my, depth, index, obj, normal, nx, ny, nz)


# Primitives: each knows its world-space bounding corners (for the screen rectangle) and how to
# cast itself into a CastTarget. Textures are evaluated later, on visible pixels only.


def _box_arr(box: tuple[int, int, int, int]) -> np.ndarray:
    return np.asarray(box, np.int64)


@dataclass
class Ellipsoid:
    center: np.ndarray  # (3,)
    axes: np.ndarray  # (3, 3) columns are the local x, y, z axes in world coordinates
    radii: np.ndarray  # (3,)

    def corners(self) -> np.ndarray:
        return self.center + (_SIGNS * self.radii) @ self.axes.T

    def _scale(self) -> np.ndarray:
        return np.ascontiguousarray(self.axes / self.radii, dtype=np.float64)

    def screen_rect(self, pose: Pose, grid: RayGrid, clip_to_image: bool):
        """The exact bounding rectangle of the projected ellipse (tangent planes)."""
        lim = _limits(grid, clip_to_image)
        k = grid.intrinsics
        out = _ellipsoid_rect(np.asarray(self.center, np.float64),
                              np.ascontiguousarray(self.axes * self.radii, np.float64),
                              pose.rotation, pose.position, k.fx, k.fy, k.cx + grid.margin_x,
                              k.cy + grid.margin_y, *lim)
        if out[0] == 0:  # straddles the camera plane: fall back to the corners
            return screen_bounds(self.corners(), pose, grid, clip_to_image)
        return None if out[0] < 0 else (out[1], out[2], out[3], out[4])

    def cast(self, tgt: CastTarget, box, obj: int, stamp_val: int = -1) -> None:
        _cast_ellipsoid(tgt.rotation, tgt.origin, tgt.inv_f, tgt.margin[0], tgt.margin[1],
                        _box_arr(box), np.asarray(self.center, np.float64), self._scale(),
                        tgt.depth, tgt.index, obj, tgt.stamp, stamp_val, tgt.amodal,
                        tgt.normal)




_SIGNS = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)


@dataclass
class VerticalCylinder:
    center_xy: np.ndarray  # (2,)
    radius: float
    z_min: float
    z_max: float

    def corners(self) -> np.ndarray:
        cx, cy = self.center_xy
        r = self.radius
        return np.array(
            [[cx + sx * r, cy + sy * r, z] for sx in (-1, 1) for sy in (-1, 1)
             for z in (self.z_min, self.z_max)]
        )

    def cast(self, tgt: CastTarget, box, obj: int, stamp_val: int = -1) -> None:
        _cast_cylinder(tgt.rotation, tgt.origin, tgt.inv_f, tgt.margin[0], tgt.margin[1],
                       _box_arr(box), float(self.center_xy[0]), float(self.center_xy[1]),
                       float(self.radius), float(self.z_min), float(self.z_max),
                       tgt.depth, tgt.index, obj, tgt.normal)




@dataclass
class AxisBox:
    """Solid axis-aligned box, seen from outside (furniture, cars, buildings)."""

    lo: np.ndarray  # (3,)
    hi: np.ndarray  # (3,)

    def corners(self) -> np.ndarray:
        return np.array(
            [[x, y, z] for x in (self.lo[0], self.hi[0]) for y in (self.lo[1], self.hi[1])
             for z in (self.lo[2], self.hi[2])]
        )

    def cast(self, tgt: CastTarget, box, obj: int, stamp_val: int = -1) -> None:
        _cast_box(tgt.rotation, tgt.origin, tgt.inv_f, tgt.margin[0], tgt.margin[1],
                  _box_arr(box), np.asarray(self.lo, np.float64), np.asarray(self.hi, np.float64),
                  tgt.depth, tgt.index, obj, tgt.normal)




@dataclass
class AxisRect:
    """Two-sided axis-aligned rectangle: ``axis`` is the normal axis (0, 1, 2) at ``offset``.

    ``lo``/``hi`` bound the two other axes, in increasing axis order.
    """

    axis: int
    offset: float
    lo: tuple[float, float]
    hi: tuple[float, float]

    def _others(self) -> tuple[int, int]:
        return tuple(a for a in range(3) if a != self.axis)  # type: ignore[return-value]

    def corners(self) -> np.ndarray:
        a, b = self._others()
        out = []
        for u in (self.lo[0], self.hi[0]):
            for v in (self.lo[1], self.hi[1]):
                p = [0.0, 0.0, 0.0]
                p[self.axis], p[a], p[b] = self.offset, u, v
                out.append(p)
        return np.array(out)

    def cast(self, tgt: CastTarget, box, obj: int, stamp_val: int = -1) -> None:
        a, b = self._others()
        _cast_rect(tgt.rotation, tgt.origin, tgt.inv_f, tgt.margin[0], tgt.margin[1],
                   _box_arr(box), self.axis, float(self.offset), a, b, float(self.lo[0]),
                   float(self.lo[1]), float(self.hi[0]), float(self.hi[1]),
                   tgt.depth, tgt.index, obj, tgt.normal)




def _limits(grid: RayGrid, clip_to_image: bool) -> tuple[int, int, int, int]:
    k = grid.intrinsics
    if clip_to_image:
        return grid.margin_x, grid.margin_y, grid.margin_x + k.width, grid.margin_y + k.height
    hp, wp = grid.padded_shape
    return 0, 0, wp, hp


def screen_bounds(
    corners_world: np.ndarray, pose: Pose, grid: RayGrid, clip_to_image: bool
) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (x0, y0, x1, y1) of the padded grid covering projected corners.

    Returns None when everything is behind the camera. An object straddling the camera plane
    is clipped at the near plane first, so a building beside the camera covers only its side.
    """
    k = grid.intrinsics
    lim = _limits(grid, clip_to_image)
    out = _project_bounds(np.ascontiguousarray(corners_world, np.float64), pose.rotation,
                          pose.position, k.fx, k.fy, k.cx + grid.margin_x, k.cy + grid.margin_y,
                          lim[0], lim[1], lim[2], lim[3])
    return None if out[0] < 0 else (out[1], out[2], out[3], out[4])


@njit(cache=True)
def _project_bounds(corners, rot, pos, fx, fy, cx, cy, lx0, ly0, lx1, ly1):
    n = corners.shape[0]
    cam = np.empty((n, 3))
    for i in range(n):
        px, py, pz = corners[i, 0] - pos[0], corners[i, 1] - pos[1], corners[i, 2] - pos[2]
        # world -> camera is the transpose of the camera-to-world rotation
        for k in range(3):
            cam[i, k] = rot[0, k] * px + rot[1, k] * py + rot[2, k] * pz
    u_min, v_min, u_max, v_max = np.inf, np.inf, -np.inf, -np.inf
    near = NEAR_PLANE_M + 1e-3
    behind = 0
    for i in range(n):
        if cam[i, 2] <= near:
            behind += 1
            continue
        u, v = cam[i, 0] / cam[i, 2] * fx + cx, cam[i, 1] / cam[i, 2] * fy + cy
        u_min, u_max = min(u_min, u), max(u_max, u)
        v_min, v_max = min(v_min, v), max(v_max, v)
    if behind == n:
        return (-1, 0, 0, 0, 0)
    if behind > 0:
        # Clip the convex hull of the corners at the near plane: its new vertices lie on
        # segments between a corner in front and one behind (all pairs cover the hull's edges).
        for i in range(n):
            for j in range(n):
                if cam[i, 2] > near and cam[j, 2] <= near:
                    s = (cam[i, 2] - near) / (cam[i, 2] - cam[j, 2])
                    x = cam[i, 0] + s * (cam[j, 0] - cam[i, 0])
                    y = cam[i, 1] + s * (cam[j, 1] - cam[i, 1])
                    u, v = x / near * fx + cx, y / near * fy + cy
                    u_min, u_max = min(u_min, u), max(u_max, u)
                    v_min, v_max = min(v_min, v), max(v_max, v)
        u_min, u_max = max(u_min, -1e7), min(u_max, 1e7)
        v_min, v_max = max(v_min, -1e7), min(v_max, 1e7)
    x0 = max(lx0, int(np.floor(u_min)) - 1)
    y0 = max(ly0, int(np.floor(v_min)) - 1)
    x1 = min(lx1, int(np.ceil(u_max)) + 1)
    y1 = min(ly1, int(np.ceil(v_max)) + 1)
    if x0 >= x1 or y0 >= y1:
        return (-1, 0, 0, 0, 0)
    return (1, x0, y0, x1, y1)


@njit(cache=True)
def _tangent_span(f, c_a, c_z, m_aa, m_az, m_zz):
    """Image-coordinate interval (offsets from the principal point) between the two planes
    through the camera centre tangent to the ellipsoid, along one image axis.

    A plane f * p_a + w * p_z = 0 holds the image line at offset -w; it touches the ellipsoid
    (centre c, shape M = B B^T in camera coordinates) when (n . c)^2 = n^T M n, a quadratic in w.
    """
    qa = c_z * c_z - m_zz
    qb = 2.0 * f * (c_a * c_z - m_az)
    qc = f * f * (c_a * c_a - m_aa)
    disc = qb * qb - 4.0 * qa * qc
    if disc < 0.0:
        disc = 0.0
    root = np.sqrt(disc)
    w1 = (-qb - root) / (2.0 * qa)
    w2 = (-qb + root) / (2.0 * qa)
    return min(-w1, -w2), max(-w1, -w2)


@njit(cache=True)
def _ellipsoid_rect(center, shape, rot, pos, fx, fy, cx, cy, lx0, ly0, lx1, ly1):
    # Centre and shape matrix B (columns = scaled axes) in camera coordinates.
    c = np.empty(3)
    b = np.empty((3, 3))
    for i in range(3):
        c[i] = (rot[0, i] * (center[0] - pos[0]) + rot[1, i] * (center[1] - pos[1])
                + rot[2, i] * (center[2] - pos[2]))
        for j in range(3):
            b[i, j] = rot[0, i] * shape[0, j] + rot[1, i] * shape[1, j] + rot[2, i] * shape[2, j]
    m = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                m[i, j] += b[i, k] * b[j, k]
    extent_z = np.sqrt(m[2, 2])
    if c[2] + extent_z <= NEAR_PLANE_M:
        return (-1, 0, 0, 0, 0)  # behind the camera
    if c[2] - extent_z <= NEAR_PLANE_M:
        return (0, 0, 0, 0, 0)  # straddles the camera plane
    u0, u1 = _tangent_span(fx, c[0], c[2], m[0, 0], m[0, 2], m[2, 2])
    v0, v1 = _tangent_span(fy, c[1], c[2], m[1, 1], m[1, 2], m[2, 2])
    x0 = max(lx0, int(np.floor(u0 + cx)) - 1)
    y0 = max(ly0, int(np.floor(v0 + cy)) - 1)
    x1 = min(lx1, int(np.ceil(u1 + cx)) + 1)
    y1 = min(ly1, int(np.ceil(v1 + cy)) + 1)
    if x0 >= x1 or y0 >= y1:
        return (-1, 0, 0, 0, 0)
    return (1, x0, y0, x1, y1)
