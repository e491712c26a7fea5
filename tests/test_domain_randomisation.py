"""Domain randomisation of InOutDoor-Sim (issue 32): opt-in, deterministic, textured, distracts."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from adafuse.cli import main
from adafuse.core.errors import AdafuseError
from adafuse.data.synth import frames as frames_module
from adafuse.data.synth.dataset import SynthConfig, generate_dataset
from adafuse.data.synth.distractors import add_distractors
from adafuse.data.synth.frames import GroundTruthPolicy, annotate_people, generate_frames
from adafuse.data.synth.geometry import AxisRect, Intrinsics, Pose, RayGrid, camera_rotation
from adafuse.data.synth.materials import Material
from adafuse.data.synth.people import Person, PersonAppearance, WalkPath
from adafuse.data.synth.randomize import (
    DomainRandomisation,
    TextureBank,
    TexturedMaterial,
    kelvin_rgb,
    randomise_people,
)
from adafuse.data.synth.render import SceneObject, render
from adafuse.data.synth.world import World
from synth_fixtures import file_digests


def _small(seed: int = 0, **kw) -> SynthConfig:
    return SynthConfig.resolve(preset="tiny", seed=seed, worlds=(1, 1, 1), frames=6,
                               size=(96, 72), **kw)




@pytest.fixture(scope="module")
def randomised(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dr") / "a"
    generate_dataset(out, _small(domain_randomisation=True), workers=1, progress=False,
                     contact_sheet=False)
    return out


def test_without_the_flag_no_randomisation_code_runs(monkeypatch):
    # Byte-identical output of the default path was checked against main's code when the flag
    # came in; a golden digest here would depend on the machine's floating-point arithmetic.
    def forbidden(*args, **kwargs):
        raise AssertionError("domain randomisation ran without the flag")

    monkeypatch.setattr(frames_module, "randomise_world", forbidden)
    cfg = SynthConfig.resolve(preset="tiny", seed=0)
    assert cfg.domain_randomisation is None
    for idx in (0, 5):
        frames = list(generate_frames(cfg.specs()[idx], 3, cfg.frame_steps[idx],
                                      cfg.intrinsics(), cfg.seed))
        assert len(frames) == 3


def test_without_the_flag_the_files_do_not_mention_it(tmp_path):
    out = tmp_path / "plain"
    generate_dataset(out, _small(), workers=1, progress=False, contact_sheet=False)
    assert "domain_randomisation" not in (out / "synth_config.json").read_text()
    assert "domain_randomisation" not in json.loads(
        (out / "annotations.json").read_text())["info"]


def test_the_flag_is_recorded_and_read_back(randomised):
    saved = json.loads((randomised / "synth_config.json").read_text())
    assert saved["domain_randomisation"] == {"texture_dir": None, "texture_files": []}
    assert SynthConfig.from_dict(
        {k: v for k, v in saved.items() if k not in ("generator", "format_version")}
    ) == _small(domain_randomisation=True)
    info = json.loads((randomised / "annotations.json").read_text())["info"]
    assert info["domain_randomisation"] == {"texture_dir": None, "texture_files": []}
    assert info["version"] == saved["format_version"] == 2  # the files mean what they meant


def test_same_seed_same_bytes_also_in_parallel_other_seed_other_bytes(randomised, tmp_path):
    again = tmp_path / "again"
    generate_dataset(again, _small(domain_randomisation=True), workers=2, progress=False,
                     contact_sheet=False)
    assert file_digests(again) == file_digests(randomised)
    other = tmp_path / "other"
    generate_dataset(other, _small(seed=1, domain_randomisation=True), workers=1,
                     progress=False, contact_sheet=False)
    a, b = file_digests(randomised), file_digests(other)
    rgb = [k for k in a if k.startswith("rgb/")]
    assert all(a[k] != b[k] for k in rgb)


def test_randomised_frames_differ_from_plain_ones_with_the_same_people():
    cfg = _small()
    spec, n, step, k = cfg.specs()[0], cfg.frames[0], cfg.frame_steps[0], cfg.intrinsics()
    plain = list(generate_frames(spec, n, step, k, 0))
    rand = list(generate_frames(spec, n, step, k, 0, randomisation=DomainRandomisation()))
    assert all((a.rgb != b.rgb).mean() > 0.5 for a, b in zip(plain, rand, strict=True))
    # The same people in the world (distractors may hide some of them).
    for a, b in zip(plain, rand, strict=True):
        assert {p["track_id"] for p in b.people} <= {p["track_id"] for p in a.people}


def _corridor_view(size=(160, 120)):
    k = Intrinsics.kinect_like(*size)
    grid = RayGrid(k, margin_x=k.width // 2, margin_y=k.height // 2)
    pose = Pose(camera_rotation(0.0, 0.0, 0.0), np.array([0.0, 0.0, 1.0]))
    return k, grid, pose


def test_distractors_have_depth_and_are_never_annotated():
    world = World(y_start=0.0, y_end=12.0, door_y=np.inf, corridor_half_width=2.4)
    added = add_distractors(world, np.random.default_rng(3))
    assert added and world.distractors is added and all(o.person == -1 for o in added)
    k, grid, pose = _corridor_view()
    floor = SceneObject(AxisRect(2, 0.0, (-3.0, -1.0), (3.0, 40.0)), Material((0.5, 0.5, 0.5)))
    person = Person(0, PersonAppearance.sample(np.random.default_rng(0)),
                    WalkPath(np.array([0.3, 5.0]), np.array([0.3, 5.01]), 0.0, 0.0, 0.0), 0)
    bare = render([floor, *person.parts(0.0)], pose, grid)
    full = render([floor, *added, *person.parts(0.0)], pose, grid)
    nearer = full.depth < bare.depth - 0.05  # where a distractor stands in front
    assert nearer.mean() > 0.03
    assert np.isfinite(full.depth[nearer]).all() and (full.person[nearer] == -1).all()
    tracks = {p["track_id"] for p in annotate_people(full, [person], k, GroundTruthPolicy())}
    assert tracks <= {0}


def _local_std(img: np.ndarray) -> float:
    """Mean standard deviation in 5x5 windows of the grey albedo, inside the wall."""
    g = img[20:100, 20:140].mean(axis=2).astype(np.float32)
    mean = cv2.blur(g, (5, 5))
    return float(np.sqrt(np.maximum(cv2.blur(g * g, (5, 5)) - mean * mean, 0)).mean())


def test_textures_raise_the_local_variance_of_walls():
    k, grid, pose = _corridor_view()
    plain = Material((0.6, 0.55, 0.5), grain=0.05)
    bank = TextureBank.draw(np.random.default_rng(0), DomainRandomisation())
    wall = AxisRect(1, 4.0, (-3.0, 0.0), (3.0, 3.0))
    base = render([SceneObject(wall, plain)], pose, grid).albedo
    for t, kind in enumerate(bank.kinds):
        textured = TexturedMaterial.of(plain, bank, t, tile_m=1.5, strength=1.0)
        albedo = render([SceneObject(wall, textured)], pose, grid).albedo
        assert _local_std(albedo) > 2 * _local_std(base), kind
        # The material's brightness stays about what it was.
        assert 0.6 < albedo.mean() / base.mean() < 1.5, kind


def test_light_colour_follows_the_colour_temperature():
    warm, cold = kelvin_rgb(2700), kelvin_rgb(6500)
    assert warm[0] > warm[1] > warm[2] and cold[2] > 0.8 * cold[0]
    assert warm[0] / warm[2] > 2 * cold[0] / cold[2]


def test_texture_dir_images_become_textures(tmp_path):
    rng = np.random.default_rng(0)
    for name in ("b.png", "a.jpg"):
        cv2.imwrite(str(tmp_path / name), rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    settings = DomainRandomisation.resolve(tmp_path)
    assert settings.texture_files == ("a.jpg", "b.png")
    bank = TextureBank.draw(np.random.default_rng(1), settings)
    assert bank.kinds.count("photo") == 2 and len(bank.maps) == len(bank.kinds)


@pytest.mark.parametrize("content", [None, b"\x89PNG but broken"])
def test_a_texture_dir_without_readable_images_is_a_clear_error(tmp_path, capsys, content):
    folder = tmp_path / "textures"
    folder.mkdir()
    if content is not None:
        (folder / "broken.png").write_bytes(content)
    with pytest.raises(AdafuseError, match=f"--texture-dir {folder}: holds no readable image"):
        _small(domain_randomisation=True, texture_dir=folder)
    code = main(["synth", "--out", str(tmp_path / "out"), "--preset", "tiny",
                 "--domain-randomisation", "--texture-dir", str(folder), "--quiet"])
    err = capsys.readouterr().err
    assert code != 0 and str(folder) in err and "no readable image" in err
    assert not (tmp_path / "out").exists()


def test_texture_dir_needs_the_flag_and_hallway_is_refused(tmp_path):
    with pytest.raises(AdafuseError, match="needs --domain-randomisation"):
        _small(texture_dir=tmp_path)
    with pytest.raises(AdafuseError, match="hallway"):
        SynthConfig.resolve(preset="hallway", domain_randomisation=True)


def test_randomised_people_carry_bags_and_vary_in_build():
    rng = np.random.default_rng(0)
    people = [Person(i, PersonAppearance.sample(rng),
                     WalkPath(np.array([0.0, 5.0]), np.array([0.0, 9.0]), 1.0, 0.0, 0.0), 0)
              for i in range(40)]
    assert all(len(p.parts(0.0)) == 13 for p in people)  # the presets' bodies
    builds = [p.appearance.build for p in people]
    randomise_people(people, np.random.default_rng(1))
    counts = {len(p.parts(0.0)) for p in people}
    assert counts == {13, 14}
    assert {p.appearance.bag for p in people} == {"", "backpack", "shoulder"}
    assert [p.appearance.build for p in people] != builds
