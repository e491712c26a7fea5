"""Domain randomisation of InOutDoor-Sim (opt-in: ``adafuse synth --domain-randomisation``).

Real backgrounds have texture; the plain-coloured walls, floors and facades of the simulator
do not, so an expert trained on them has never seen a textured "not a person". With
randomisation on, every sequence also draws, from its own random stream (so the world itself,
its people and its sensor noise stay what they are without it):

- a bank of procedural textures (multi-octave value noise, stripes, tiles, bricks, wood grain,
  plaid, blotches) and, with ``texture_dir``, photographs of the user's, mapped onto walls,
  floors, ceilings, facades, the ground, furniture, distractors and clothes (planar mapping
  along the surface's dominant normal axis, a mip level per pixel from its footprint);
- the colour temperature (2700-6500 K) and intensity of the lamps and of the daylight;
- distractors shaped like what the experts mistake for people (`distractors.py`);
- varied builds and bags of the people (`randomise_people`).

Without it nothing here runs: the presets keep their bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import cv2
import numpy as np
from numba import njit

from adafuse.core.errors import AdafuseError
from adafuse.data.synth.distractors import add_distractors
from adafuse.data.synth.materials import Material, tileable_noise
from adafuse.data.synth.people import clothing_materials

TEXTURE_SIZE = 128  # texels per side (a power of two: coordinates wrap with a mask)
TEXTURE_LEVELS = 5  # mip levels, each blurred twice as much as the one before
PROCEDURAL_TEXTURES = 12  # per sequence
PHOTO_TEXTURES = 4  # at most, per sequence, drawn from texture_dir
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
KINDS = ("noise", "stripes", "tiles", "bricks", "wood", "plaid", "blotches")
CLOTH_KINDS = ("noise", "stripes", "plaid", "blotches")


@dataclass(frozen=True)
class DomainRandomisation:
    """The randomisation's settings, part of `SynthConfig` (None: off).

    ``texture_dir``: a folder of people-free photographs used as textures besides the
    procedural ones; ``texture_files``: its readable images (names, sorted), fixed when the
    config is resolved so every worker uses the same ones.
    """

    texture_dir: str | None = None
    texture_files: tuple[str, ...] = ()

    @classmethod
    def resolve(cls, texture_dir: str | Path | None) -> DomainRandomisation:
        if texture_dir is None:
            return cls()
        folder = Path(texture_dir)
        names = sorted(p.name for p in folder.iterdir()
                       if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES) \
            if folder.is_dir() else []
        readable = tuple(n for n in names if cv2.imread(str(folder / n)) is not None)
        if not readable:
            what = "is not a folder" if not folder.is_dir() else (
                f"holds no readable image ({', '.join(IMAGE_SUFFIXES)}, read with OpenCV)")
            raise AdafuseError(f"--texture-dir {folder}: {what}")
        return cls(str(folder), readable)

    @classmethod
    def from_dict(cls, d: dict | None) -> DomainRandomisation | None:
        if d is None:
            return None
        return cls(d.get("texture_dir"), tuple(d.get("texture_files", ())))


# ---------------------------------------------------------------------------------------------
# Textures
# ---------------------------------------------------------------------------------------------


def _colour(rng: np.random.Generator, lo: float = 0.05, hi: float = 0.8) -> np.ndarray:
    return rng.uniform(lo, hi, 3).astype(np.float32)


def _pair(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two colours of a pattern: a colour and a darker shade of it (70%) or another colour,
    at least 1.6 times darker, so that the pattern shows."""
    c1 = _colour(rng, 0.25, 0.9)
    if rng.random() < 0.7:
        c2 = c1 * rng.uniform(0.15, 0.55) + _colour(rng, 0.0, 0.08)
    else:
        c2 = _colour(rng, 0.02, 0.8)
        c2 = c2 * min(1.0, float(c1.mean() / (1.6 * c2.mean())))
    return c1, c2.astype(np.float32)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a + (b - a) * t[..., None]


def _coords(size: int) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:size, 0:size].astype(np.float32) / size
    return u, v


def procedural_texture(kind: str, rng: np.random.Generator, size: int = TEXTURE_SIZE
                       ) -> np.ndarray:
    """(size, size, 3) tileable linear RGB of pattern ``kind`` (one of `KINDS`)."""
    u, v = _coords(size)
    c1, c2 = _pair(rng)
    n = tileable_noise(rng, size, ((4, 0.5), (16, 0.3), (64, 0.2)))
    if kind == "noise":
        octaves = tuple((cells, float(rng.uniform(0.3, 1.0))) for cells in (4, 8, 16, 32, 64, 128))
        t = 0.5 + 0.5 * tileable_noise(rng, size, octaves)
        return _mix(c1, c2, t)
    if kind == "stripes":
        k = int(rng.integers(2, 17))
        coord = u if rng.random() < 0.5 else v
        duty = rng.uniform(0.2, 0.7)
        t = ((coord * k) % 1.0 < duty).astype(np.float32)
        return _mix(c1, c2, t) * (1 + 0.1 * n[..., None])
    if kind == "plaid":
        k1, k2 = int(rng.integers(2, 9)), int(rng.integers(2, 9))
        t = 0.5 * ((u * k1) % 1.0 < 0.35) + 0.5 * ((v * k2) % 1.0 < 0.35)
        return _mix(c1, c2, t.astype(np.float32)) * (1 + 0.08 * n[..., None])
    if kind in ("tiles", "bricks"):
        rows = int(rng.integers(2, 9))
        cols = rows if kind == "tiles" else max(1, rows // 2)
        grout = float(rng.uniform(0.03, 0.1))
        y = v * rows
        x = u * cols + (0.5 * (np.floor(y) % 2) if kind == "bricks" else 0.0)
        fx, fy = x % 1.0, y % 1.0
        joint = (np.minimum(fx, 1 - fx) * (1 if kind == "tiles" else 2) < grout) | (
            np.minimum(fy, 1 - fy) < grout)
        cell = (np.floor(x) % cols) * 131 + np.floor(y) * 17
        jitter = rng.uniform(0.75, 1.25, 64).astype(np.float32)[(cell % 64).astype(int)]
        face = c1 * jitter[..., None] * (1 + 0.15 * n[..., None])
        mortar = np.broadcast_to(c2 * 0.5 + 0.3, face.shape)
        return np.where(joint[..., None], mortar, face)
    if kind == "wood":
        rings = int(rng.integers(4, 24))
        along = u if rng.random() < 0.5 else v
        t = 0.5 + 0.5 * np.sin(2 * np.pi * (rings * along + 1.5 * n))
        return _mix(c1 * 0.6, c1, t.astype(np.float32) ** 2)
    if kind == "blotches":
        c3 = _colour(rng)
        t = tileable_noise(rng, size, ((4, 0.6), (8, 0.3), (32, 0.1)))
        cut = rng.uniform(-0.2, 0.2)
        out = np.where((t < cut)[..., None], c1, c2)
        return np.where((t > cut + 0.35)[..., None], c3, out)
    raise ValueError(f"unknown texture kind {kind!r}")


def photo_texture(path: Path, size: int = TEXTURE_SIZE) -> np.ndarray:
    """A photograph as a (size, size, 3) linear RGB texture: centre square, area-resized."""
    bgr = cv2.imread(str(path))
    if bgr is None:
        raise AdafuseError(f"--texture-dir: cannot read {path}")
    h, w = bgr.shape[:2]
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    square = cv2.resize(bgr[y0:y0 + s, x0:x0 + s], (size, size), interpolation=cv2.INTER_AREA)
    return (square[..., ::-1].astype(np.float32) / 255.0) ** 2.2


def _normalised(tex: np.ndarray) -> np.ndarray:
    """A modulation of mean luminance 1 (the material's colour keeps its brightness)."""
    lum = float((tex @ np.array([0.2126, 0.7152, 0.0722], np.float32)).mean())
    return np.clip(tex / max(lum, 1e-3), 0.05, 3.0).astype(np.float32)


def mip_levels(tex: np.ndarray, levels: int = TEXTURE_LEVELS) -> np.ndarray:
    """(levels, S, S, 3): the texture and ever more blurred copies (wrapped, tileable)."""
    s = tex.shape[0]
    out = [tex]
    tiled = np.tile(tex, (3, 3, 1))
    for lvl in range(1, levels):
        blurred = cv2.GaussianBlur(tiled, (0, 0), sigmaX=0.6 * 2 ** lvl)
        out.append(blurred[s:2 * s, s:2 * s])
    return np.stack(out).astype(np.float32)


@dataclass
class TextureBank:
    """One sequence's textures: (N, levels, S, S, 3) modulations; which are for clothes."""

    maps: np.ndarray
    kinds: tuple[str, ...]

    @classmethod
    def draw(cls, rng: np.random.Generator, settings: DomainRandomisation) -> TextureBank:
        kinds = [KINDS[i % len(KINDS)] for i in range(PROCEDURAL_TEXTURES)]
        maps = [procedural_texture(kind, rng) for kind in kinds]
        if settings.texture_files:
            n = min(PHOTO_TEXTURES, len(settings.texture_files))
            picked = sorted(rng.choice(len(settings.texture_files), n, replace=False))
            for i in picked:
                maps.append(photo_texture(Path(settings.texture_dir) / settings.texture_files[i]))
                kinds.append("photo")
        return cls(np.stack([mip_levels(_normalised(m)) for m in maps]), tuple(kinds))

    def apply(self, albedo: np.ndarray, owner: np.ndarray, world: np.ndarray,
              normal: np.ndarray, depth: np.ndarray, materials: list, fx: float) -> None:
        """Modulate ``albedo`` (H, W, 3) in place where the owner's material is textured.

        ``owner``: (H, W) row into ``materials`` (row 0 = sky, then `render`'s material rows).
        """
        rows = np.zeros((len(materials), 3))
        rows[:, 0] = -1
        for r, mat in enumerate(materials):
            if isinstance(mat, TexturedMaterial) and mat.bank is self:
                rows[r] = (mat.texture, mat.tile_m, mat.strength)
        _texture_kernel(owner, world, normal, depth, 1.0 / fx, rows, self.maps, albedo)

    def pick(self, rng: np.random.Generator, cloth: bool = False) -> int:
        allowed = CLOTH_KINDS + ("photo",) if cloth else KINDS + ("photo",)
        choices = [i for i, k in enumerate(self.kinds) if k in allowed]
        return int(choices[int(rng.integers(len(choices)))])


@dataclass
class TexturedMaterial(Material):
    """A `Material` whose albedo is modulated by texture ``texture`` of ``bank``: one tile
    spans ``tile_m`` metres; ``strength`` 0 is the plain material, 1 the full modulation."""

    texture: int = -1
    tile_m: float = 1.0
    strength: float = 1.0
    bank: TextureBank | None = None

    @classmethod
    def of(cls, base: Material, bank: TextureBank, texture: int, tile_m: float,
           strength: float) -> TexturedMaterial:
        values = {f.name: getattr(base, f.name) for f in fields(Material)}
        return cls(**values, texture=texture, tile_m=tile_m, strength=strength, bank=bank)


@njit(cache=True, fastmath=True)
def _texture_kernel(owner, world, normal, depth, inv_fx, rows, maps, albedo):
    size = maps.shape[2]
    levels = maps.shape[1]
    for i in range(owner.shape[0]):
        for j in range(owner.shape[1]):
            m = owner[i, j]
            t = int(rows[m, 0])
            if m == 0 or t < 0:
                continue
            nx, ny, nz = abs(normal[i, j, 0]), abs(normal[i, j, 1]), abs(normal[i, j, 2])
            x, y, z = world[i, j, 0], world[i, j, 1], world[i, j, 2]
            if nz >= nx and nz >= ny:
                a, b = x, y
            elif nx >= ny:
                a, b = y, -z
            else:
                a, b = x, -z
            per_tile = size / rows[m, 1]
            footprint = depth[i, j] * inv_fx * per_tile  # texels per pixel
            lvl = 0
            while footprint > 1.5 and lvl < levels - 1:
                footprint *= 0.5
                lvl += 1
            tu = int(np.floor(a * per_tile)) & (size - 1)
            tv = int(np.floor(b * per_tile)) & (size - 1)
            s = rows[m, 2]
            for c in range(3):
                v = albedo[i, j, c] * (1.0 - s + s * maps[t, lvl, tv, tu, c])
                albedo[i, j, c] = min(max(v, 0.0), 1.0)


def texture_world(world, bank: TextureBank, rng: np.random.Generator) -> None:
    """Put textures on the static scene's materials (shared materials stay shared)."""
    done: dict[int, Material] = {}
    for obj in world.static:
        mat = obj.material
        if id(mat) in done:
            obj.material = done[id(mat)]
            continue
        new = mat
        if type(mat) is Material and mat.ir > 0.02 and rng.random() < 0.85:
            new = TexturedMaterial.of(mat, bank, bank.pick(rng), float(rng.uniform(0.4, 4.0)),
                                      float(rng.uniform(0.5, 1.0)))
        done[id(mat)] = new
        obj.material = new


def randomise_people(people, rng: np.random.Generator) -> None:
    """Builds from 0.72 to 1.44 (the build factor times 0.85-1.2); a backpack (20%) or a
    shoulder bag (15%) of a cloth-like colour."""
    for person in people:
        app = person.appearance
        app.build = float(app.build * rng.uniform(0.85, 1.2))
        kind = rng.random()
        app.bag = "backpack" if kind < 0.2 else "shoulder" if kind < 0.35 else ""
        app.bag_colour = tuple(float(v) for v in rng.uniform(0.02, 0.6, 3))
        person._materials = None


def texture_clothes(people, bank: TextureBank, rng: np.random.Generator) -> None:
    """Textured shirts and trousers (60% of each), via the people's material cache."""
    for person in people:
        mats = clothing_materials(person.appearance, person.zone)
        for key in ("shirt", "trousers"):
            if rng.random() < 0.6:
                mats[key] = TexturedMaterial.of(mats[key], bank, bank.pick(rng, cloth=True),
                                                float(rng.uniform(0.15, 0.7)),
                                                float(rng.uniform(0.5, 1.0)))
        person._materials = mats


# ---------------------------------------------------------------------------------------------
# Light
# ---------------------------------------------------------------------------------------------


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """Linear RGB of a black body at ``kelvin`` (Planck's law at 610, 550 and 465 nm),
    scaled to luminance 1."""
    lam = np.array([610e-9, 550e-9, 465e-9])
    c2 = 1.4388e-2  # m K
    radiance = lam ** -5 / np.expm1(c2 / (lam * kelvin))
    rgb = radiance / radiance[1]
    return (rgb / float(rgb @ np.array([0.2126, 0.7152, 0.0722]))).astype(np.float32)


@dataclass(frozen=True)
class LightRandomisation:
    """Per sequence: lamp and daylight colours and intensity factors."""

    indoor_kelvin: float
    outdoor_kelvin: float
    indoor_scale: float
    outdoor_scale: float

    @classmethod
    def draw(cls, rng: np.random.Generator, time_of_day: str) -> LightRandomisation:
        outdoor = (4500.0, 6500.0) if time_of_day == "midday" else (2700.0, 4500.0)
        return cls(indoor_kelvin=float(rng.uniform(2700.0, 6500.0)),
                   outdoor_kelvin=float(rng.uniform(*outdoor)),
                   indoor_scale=float(np.exp(rng.uniform(np.log(0.6), np.log(1.6)))),
                   outdoor_scale=float(np.exp(rng.uniform(np.log(0.7), np.log(1.4)))))

    def indoor_tint(self) -> np.ndarray:
        return kelvin_rgb(self.indoor_kelvin)

    def apply(self, light_const: dict) -> dict:
        """The sequence's light constants (`frames.sequence_lighting`) recoloured and scaled;
        dusk keeps its blue sky on top of the street lamps' colour."""
        out = dict(light_const)
        out["sky_lux"] = light_const["sky_lux"] * self.outdoor_scale
        out["sun_lux"] = light_const["sun_lux"] * self.outdoor_scale
        out["outdoor_tint"] = (np.asarray(light_const["outdoor_tint"], np.float32)
                               * kelvin_rgb(self.outdoor_kelvin))
        return out


# ---------------------------------------------------------------------------------------------
# A sequence
# ---------------------------------------------------------------------------------------------


def randomise_world(world, settings: DomainRandomisation, key: tuple[int, ...],
                    time_of_day: str) -> LightRandomisation:
    """Randomise ``world`` in place (distractors, textures, people) and draw its light.

    ``key``: the sequence's (seed, *world) key; the randomisation's stream is
    ``SeedSequence([*key, 2])``, apart from the world's (0) and the frames' noise (1).
    """
    rng = np.random.default_rng(np.random.SeedSequence([*key, 2]))
    light = LightRandomisation.draw(rng, time_of_day)
    bank = TextureBank.draw(rng, settings)
    add_distractors(world, rng)
    texture_world(world, bank, rng)
    randomise_people(world.people, rng)
    texture_clothes(world.people, bank, rng)
    return light
