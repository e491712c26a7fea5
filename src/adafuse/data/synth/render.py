"""Z-buffered ray casting of a list of scene objects into per-pixel geometry buffers.

The buffers hold what both sensor models need: depth, normal, albedo, infrared reflectivity,
lighting zone, world position and which person (if any) owns the pixel. People are also
measured whole (amodal) on a padded canvas, so the ground truth can say how much of each person
is hidden by other objects or cut by the image border.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adafuse.data.synth.geometry import CastTarget, Pose, RayGrid, screen_bounds
from adafuse.data.synth.materials import PARAM_SIZE, shade_pixels

ZONE_INDOOR, ZONE_OUTDOOR, ZONE_SKY = 0, 1, 2


@dataclass
class SceneObject:
    """One primitive with its material; ``person`` >= 0 marks a body part of that person."""

    shape: object  # a geometry primitive with corners() and intersect()
    material: object  # a Material or PosterMaterial: params() for the shading table, zone
    person: int = -1


@dataclass
class GeometryBuffers:
    """Per-pixel results of a render at image size (H, W).

    depth: (H, W) float32 metres along the optical axis, np.inf where nothing was hit (sky).
    normal: (H, W, 3) unit world normals. albedo: (H, W, 3) linear. ir: (H, W) reflectivity.
    zone: (H, W) int8 (ZONE_*). world: (H, W, 3) hit points. person: (H, W) int16, -1 = none.
    amodal: person -> (pixels of the whole person on the padded canvas, of them inside image).
    """

    depth: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    ir: np.ndarray
    zone: np.ndarray
    world: np.ndarray
    person: np.ndarray
    rays_world: np.ndarray  # (H, W, 3) world ray directions (camera z component 1)
    ray_length: np.ndarray  # (H, W) their Euclidean lengths
    amodal: dict[int, tuple[int, int]]
    amodal_boxes: dict[int, tuple[int, int, int, int]]


def render(objects: list[SceneObject], pose: Pose, grid: RayGrid,
           outdoor_portal: tuple[int, int, int, int] | None | bool = True) -> GeometryBuffers:
    """Ray-cast ``objects`` from ``pose``; shade only the pixels that stay visible.

    ``outdoor_portal``: True when outdoor objects may be anywhere in view; from inside the
    corridor, the padded-grid rectangle of the door (the street can only be seen through it)
    or None when the door is out of view. Outdoor scenery is cast inside that rectangle only;
    people are always cast whole, since their amodal extent must not be clipped.
    """
    k = grid.intrinsics
    h, w = k.height, k.width
    win_y, win_x = grid.image_window()
    tgt = CastTarget(
        rotation=np.ascontiguousarray(pose.rotation, np.float64),
        origin=np.asarray(pose.position, np.float64),
        inv_f=np.array([1.0 / k.fx, 1.0 / k.fy, k.cx, k.cy]),
        margin=(grid.margin_x, grid.margin_y),
        depth=np.full((h, w), np.inf, np.float32),
        normal=np.zeros((h, w, 3), np.float32),
        index=np.full((h, w), -1, np.int32),
        stamp=np.full(grid.padded_shape, -1, np.int32),
        amodal=np.zeros(6, np.int64),
    )
    amodal: dict[int, tuple[int, int]] = {}
    amodal_boxes: dict[int, tuple[int, int, int, int]] = {}
    current_person = None
    for i, obj in enumerate(objects):
        is_person = obj.person >= 0
        if is_person and obj.person != current_person:
            _store_amodal(tgt, current_person, amodal, amodal_boxes, grid)
            current_person = obj.person
            tgt.amodal[:] = (0, 0, 1 << 30, 1 << 30, -1, -1)
        rect = getattr(obj.shape, "screen_rect", None)
        if rect is not None:
            bounds = rect(pose, grid, clip_to_image=not is_person)
        else:
            bounds = screen_bounds(obj.shape.corners(), pose, grid, clip_to_image=not is_person)
        if bounds is not None and outdoor_portal is not True and not is_person \
                and obj.material.zone == ZONE_OUTDOOR:
            bounds = _intersect(bounds, outdoor_portal)
        if bounds is None:
            continue
        obj.shape.cast(tgt, bounds, i, obj.person if is_person else -1)
    _store_amodal(tgt, current_person, amodal, amodal_boxes, grid)

    rays_img = (grid.rays_camera[win_y, win_x] @ pose.rotation.T.astype(np.float32)).astype(
        np.float32)
    depth = tgt.depth
    finite = np.isfinite(depth)
    world = tgt.origin.astype(np.float32) + np.where(finite, depth, 0.0)[..., None] * rays_img

    # Per-object tables, with a sentinel row 0 for "nothing hit" (the sky).
    rows: list[np.ndarray] = [np.zeros(PARAM_SIZE)]
    row_materials: list = [None]
    material_row: dict[int, int] = {}
    mat_of_obj = np.zeros(len(objects) + 1, np.int32)
    zone_of_obj = np.full(len(objects) + 1, ZONE_SKY, np.int8)
    person_of_obj = np.full(len(objects) + 1, -1, np.int16)
    for i, obj in enumerate(objects):
        key = id(obj.material)
        if key not in material_row:
            material_row[key] = len(rows)
            rows.append(obj.material.params())
            row_materials.append(obj.material)
        mat_of_obj[i + 1] = material_row[key]
        zone_of_obj[i + 1] = obj.material.zone
        person_of_obj[i + 1] = obj.person
    owner = tgt.index + 1
    zone = zone_of_obj[owner]
    person = person_of_obj[owner]
    albedo, ir = shade_pixels(mat_of_obj[owner], world, np.stack(rows))
    # Domain randomisation's textured materials (randomize.TexturedMaterial) carry a bank.
    banks = [m.bank for m in row_materials if getattr(m, "bank", None) is not None]
    if banks:
        banks[0].apply(albedo, mat_of_obj[owner], world, tgt.normal, depth, row_materials, k.fx)
    return GeometryBuffers(
        depth=depth, normal=tgt.normal, albedo=albedo, ir=ir, zone=zone, world=world,
        person=person, rays_world=rays_img, ray_length=grid.ray_length, amodal=amodal,
        amodal_boxes=amodal_boxes,
    )


def _store_amodal(tgt: CastTarget, pid: int | None, amodal: dict, boxes: dict,
                  grid: RayGrid) -> None:
    """Record the finished person's amodal pixel counts and box (in image coordinates)."""
    if pid is None or tgt.amodal[0] == 0:
        return
    total, inside, x0, y0, x1, y1 = (int(v) for v in tgt.amodal)
    amodal[pid] = (total, inside)
    boxes[pid] = (x0 - grid.margin_x, y0 - grid.margin_y, x1 - grid.margin_x, y1 - grid.margin_y)


def _intersect(a: tuple[int, int, int, int], b: tuple[int, int, int, int] | None):
    if b is None:
        return None
    x0, y0, x1, y1 = max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3])
    return (x0, y0, x1, y1) if x0 < x1 and y0 < y1 else None
