"""Write an InOutDoor-Sim dataset folder: PNG frames streamed to disk and one COCO annotations.json.

Layout (see docs/dataset.md):

    DIR/annotations.json            COCO, with adafuse's extra fields
    DIR/rgb/<seq>/<frame>.png       8-bit RGB
    DIR/depth/<seq>/<frame>.png     16-bit depth in millimetres, 0 = no reading
    DIR/synth_config.json           the resolved generator settings
    DIR/contact_sheet.png           sample frames per condition
    DIR/people.png                  counted people's box heights and distances per split

The dataset is built in a hidden sibling folder and moved into place at the end, so an
interrupted run never leaves a half-written dataset under the requested name.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
from tqdm import tqdm

from adafuse.core.errors import AdafuseError
from adafuse.data.annotations import (
    FORMAT_VERSION,
    SIM_GENERATOR,
    check_dataset_output,
    load_annotations,
)
from adafuse.data.synth.contact_sheet import write_contact_sheet
from adafuse.data.synth.frames import CONDITIONS, GroundTruthPolicy, generate_frames
from adafuse.data.synth.geometry import Intrinsics
from adafuse.data.synth.hallway import (
    HALLWAY_CONDITIONS,
    HallwaySpec,
    generate_hallway_frames,
    hallway_info,
    hallway_specs,
)
from adafuse.data.synth.randomize import DomainRandomisation
from adafuse.data.synth.sequences import FPS, PRESETS, SPLITS, SequenceSpec, sequence_specs
from adafuse.data.synth.statistics import format_statistics, write_people_figure

DATASET_NAME = "InOutDoor-Sim"
# Fast zlib, run-length matching and the "sub" filter only: on noisy sensor frames this
# encodes in about 60% of the time of libpng's adaptive filters for 5% larger files.
_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
        cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


@dataclass(frozen=True)
class SynthConfig:
    """Everything that determines the dataset's bytes."""

    preset: str
    seed: int
    sequences: tuple[int, int, int]  # (train, val, test) sequences, one world each
    frames: tuple[int, ...]  # per sequence
    frame_steps: tuple[int, ...]  # per sequence: keep every n-th frame of the 30 Hz stream
    width: int
    height: int
    # Domain randomisation (randomize.py), None = off: then neither synth_config.json nor
    # annotations.json mentions it and every file keeps the bytes it had before it existed.
    domain_randomisation: DomainRandomisation | None = None

    @classmethod
    def resolve(cls, preset: str = "default", seed: int = 0, frames: int | None = None,
                size: tuple[int, int] | None = None,
                worlds: tuple[int, int, int] | None = None,
                domain_randomisation: bool = False,
                texture_dir: str | Path | None = None) -> SynthConfig:
        if texture_dir is not None and not domain_randomisation:
            raise AdafuseError("--texture-dir needs --domain-randomisation")
        if preset not in PRESETS:
            raise AdafuseError(
                f"unknown preset {preset!r}; choose one of: {', '.join(PRESETS)}")
        if seed < 0:
            raise AdafuseError(f"--seed must be >= 0, got {seed}")
        p = PRESETS[preset]
        counts = p.sequences if worlds is None else tuple(int(n) for n in worlds)
        if len(counts) != 3 or min(counts) < 1:
            raise AdafuseError(
                f"--worlds needs three counts >= 1 (train, val, test), got {counts}")
        # Per sequence; a hallway world has one sequence per sensor.
        base = tuple(f for n, f in zip(counts, p.frames, strict=True)
                     for _ in range(n * p.cameras))
        per_seq = base
        steps = (p.frame_step,) * len(base)
        if frames is not None:
            if frames < len(base):
                raise AdafuseError(
                    f"--frames must be at least {len(base)} (one per sequence), got {frames}")
            # Keep the preset's proportions between sequences.
            total = sum(base)
            per_seq = tuple(max(1, round(frames * f / total)) for f in base)
            per_seq = per_seq[:-1] + (max(1, frames - sum(per_seq[:-1])),)
            # Same route and the same conditions, sampled more or less densely.
            steps = tuple(max(1, (f * p.frame_step) // n) for f, n in zip(base, per_seq,
                                                                          strict=True))
        width, height = size if size is not None else (p.width, p.height)
        if width < 64 or height < 48 or width > 4096 or height > 4096:
            raise AdafuseError(f"--size must be between 64x48 and 4096x4096, got {width}x{height}")
        if p.scene == "hallway" and width >= height:
            raise AdafuseError(
                f"the hallway preset's sensors are mounted vertically: --size must be portrait "
                f"(width < height), e.g. 240x320, got {width}x{height}")
        randomisation = None
        if domain_randomisation:
            if p.scene == "hallway":
                raise AdafuseError("--domain-randomisation is not available for the hallway "
                                   "preset yet; use a route preset (tiny, default, full)")
            randomisation = DomainRandomisation.resolve(texture_dir)
        return cls(preset, seed, counts, tuple(int(n) for n in per_seq),
                   tuple(int(s) for s in steps), width, height, randomisation)

    @property
    def hallway(self) -> bool:
        return PRESETS[self.preset].scene == "hallway"

    def specs(self) -> tuple[SequenceSpec, ...] | tuple[HallwaySpec, ...]:
        """The sequences, in the order of ``frames`` and ``frame_steps``."""
        if self.hallway:
            p = PRESETS[self.preset]
            # The preset's durations, so --frames samples the same seconds of each world.
            return hallway_specs(self.sequences, tuple(f * p.frame_step / FPS for f in p.frames))
        return sequence_specs(self.sequences, self.seed)

    def intrinsics(self) -> Intrinsics:
        """The colour camera's intrinsics (the depth sensor is registered to it)."""
        if self.hallway:
            return Intrinsics.kinect_portrait(self.width, self.height)
        return Intrinsics.kinect_like(self.width, self.height)

    @classmethod
    def from_dict(cls, d: dict) -> SynthConfig:
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        values["domain_randomisation"] = DomainRandomisation.from_dict(
            d.get("domain_randomisation"))
        return cls(**values)

    def to_dict(self) -> dict:
        """The settings as synth_config.json records them (no randomisation key when off)."""
        d = asdict(self)
        if d["domain_randomisation"] is None:
            del d["domain_randomisation"]
        return d


def parse_worlds(text: str) -> tuple[int, int, int]:
    try:
        counts = tuple(int(v) for v in text.split(","))
    except ValueError:
        counts = ()
    if len(counts) != 3:
        raise AdafuseError(f"--worlds must look like 16,4,4 (train, val, test), got {text!r}")
    return counts


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise AdafuseError(f"--size must look like 640x480, got {text!r}") from None
    return w, h


def _check_output(out: Path, overwrite: bool) -> None:
    check_dataset_output(out, overwrite=overwrite, marker="synth_config.json",
                         kind="an InOutDoor-Sim dataset")


def _write_sequence(job: tuple) -> tuple[str, int]:
    """Worker: render one sequence into ``root``; records go to JSON-lines files."""
    root, cfg_dict, seq_index, counter = job
    cfg = SynthConfig.from_dict(cfg_dict)
    spec = cfg.specs()[seq_index]
    k = cfg.intrinsics()
    root = Path(root)
    (root / "rgb" / spec.name).mkdir(parents=True, exist_ok=True)
    (root / "depth" / spec.name).mkdir(parents=True, exist_ok=True)
    records = root / "_records" / f"{spec.name}.jsonl"
    with open(records, "w") as fh:
        if isinstance(spec, HallwaySpec):
            frames = generate_hallway_frames(spec, cfg.frames[seq_index],
                                             cfg.frame_steps[seq_index], k, cfg.seed)
        else:
            frames = generate_frames(spec, cfg.frames[seq_index], cfg.frame_steps[seq_index],
                                     k, cfg.seed, randomisation=cfg.domain_randomisation)
        for frame in frames:
            stem = f"{frame.index:06d}.png"
            rgb_rel = f"rgb/{spec.name}/{stem}"
            depth_rel = f"depth/{spec.name}/{stem}"
            cv2.imwrite(str(root / rgb_rel), frame.rgb[..., ::-1], _PNG)
            cv2.imwrite(str(root / depth_rel), frame.depth_mm, _PNG)
            fh.write(json.dumps({
                "sequence": spec.name, "frame_index": frame.index, "timestamp": frame.timestamp,
                "rgb": rgb_rel, "depth": depth_rel, "conditions": frame.conditions,
                "people": frame.people,
            }) + "\n")
            if counter is not None:
                with counter.get_lock():
                    counter.value += 1
    return spec.name, cfg.frames[seq_index]


def generate_dataset(out: str | Path, cfg: SynthConfig, overwrite: bool = False,
                     workers: int | None = None, progress: bool = True,
                     contact_sheet: bool = True) -> Path:
    """Build the dataset described by ``cfg`` into ``out`` and return its annotations path."""
    out = Path(out)
    _check_output(out, overwrite)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.resolve().parent))
    try:
        (staging / "_records").mkdir()
        n_seq = len(cfg.frames)
        workers = workers or min(n_seq, os.cpu_count() or 1)
        total = sum(cfg.frames)
        cfg_dict = cfg.to_dict()
        # In a log file (not a terminal) a bar that redraws ten times a second is noise.
        bar = tqdm(total=total, desc="synth", unit="frame", disable=not progress,
                   mininterval=0.1 if sys.stderr.isatty() else 5.0)
        # The longest sequences first, so the pool finishes them together.
        order = sorted(range(n_seq), key=lambda i: -cfg.frames[i])
        if workers <= 1:
            for i in order:
                _write_sequence((str(staging), cfg_dict, i, None))
                bar.update(cfg.frames[i])
        else:
            ctx = mp.get_context("spawn")  # fork is unsafe with threads in torch/cv2/numba
            counter = ctx.Value("i", 0)
            with ctx.Pool(workers, initializer=_init_worker, initargs=(counter,)) as pool:
                pending = pool.map_async(_write_sequence_shared,
                                         [(str(staging), cfg_dict, i) for i in order])
                while not pending.ready():
                    pending.wait(0.25)
                    bar.update(counter.value - bar.n)
                pending.get()  # re-raises a worker's exception
                bar.update(total - bar.n)
        bar.close()
        _write_annotations(staging, cfg)
        shutil.rmtree(staging / "_records")
        (staging / "synth_config.json").write_text(
            json.dumps({"generator": SIM_GENERATOR, "format_version": FORMAT_VERSION,
                        **cfg_dict}, indent=2) + "\n")
        if contact_sheet:
            written = load_annotations(staging / "annotations.json")
            write_contact_sheet(written, staging, staging / "contact_sheet.png")
            write_people_figure(written, staging / "people.png")
        if out.exists():
            shutil.rmtree(out)
        staging.rename(out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out / "annotations.json"


_COUNTER = None


def _init_worker(counter) -> None:
    global _COUNTER
    _COUNTER = counter


def _write_sequence_shared(job: tuple) -> tuple[str, int]:
    return _write_sequence((*job, _COUNTER))


def _write_annotations(root: Path, cfg: SynthConfig) -> None:
    """Stream the per-sequence records into one COCO file, in sequence then frame order."""
    k = cfg.intrinsics()
    specs = cfg.specs()
    splits: dict[str, list[str]] = {split: [] for split in SPLITS}
    for spec in specs:
        splits[spec.split].append(spec.name)
    description = (f"{DATASET_NAME} hallway: three fixed vertical RGB-D sensors, people "
                   "passing (RGB-D People's set-up)" if cfg.hallway
                   else f"{DATASET_NAME}: synthetic changing-conditions RGB-D people")
    info = {"description": description,
            "version": FORMAT_VERSION, "generator": SIM_GENERATOR, "seed": cfg.seed,
            "preset": cfg.preset, "capture_fps": FPS,
            "frame_steps": dict(zip([s.name for s in specs], cfg.frame_steps, strict=True)),
            "times_of_day": {s.name: s.time_of_day for s in specs}}
    if cfg.hallway:
        info["rig"] = hallway_info()
    if cfg.domain_randomisation is not None:
        info["domain_randomisation"] = asdict(cfg.domain_randomisation)
    header = {
        "info": info,
        "licenses": [],
        "categories": [{"id": 1, "name": "person", "supercategory": "person"}],
        "modalities": {"rgb": {"folder": "rgb", "encoding": "png, 8-bit RGB"},
                       "depth": {"folder": "depth",
                                 "encoding": "png, 16-bit millimetres, 0 = no reading"}},
        "intrinsics": {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy,
                       "cx": k.cx, "cy": k.cy},
        "splits": splits,
        "condition_labels": list(HALLWAY_CONDITIONS if cfg.hallway else CONDITIONS),
        "ignore_policy": asdict(GroundTruthPolicy()),
    }
    image_id = ann_id = 0
    split_of = {spec.name: spec.split for spec in specs}
    with open(root / "annotations.json", "w") as out, \
            open(root / "_records" / "annotations.jsonl", "w") as anns:
        body = json.dumps(header)[:-1]
        out.write(body + ', "images": [')
        first = True
        for spec in specs:
            with open(root / "_records" / f"{spec.name}.jsonl") as fh:
                for line in fh:
                    rec = json.loads(line)
                    image_id += 1
                    image = {
                        "id": image_id, "file_name": rec["rgb"], "width": k.width,
                        "height": k.height, "sequence": rec["sequence"],
                        "frame_index": rec["frame_index"], "timestamp": rec["timestamp"],
                        "split": split_of[rec["sequence"]],
                        "modalities": {"rgb": rec["rgb"], "depth": rec["depth"]},
                        "conditions": rec["conditions"],
                    }
                    out.write(("" if first else ",") + json.dumps(image))
                    first = False
                    for person in rec["people"]:
                        ann_id += 1
                        x0, y0, x1, y1 = person.pop("bbox_xyxy")
                        anns.write(json.dumps({
                            "id": ann_id, "image_id": image_id, "category_id": 1,
                            "bbox": [x0, y0, x1 - x0, y1 - y0], "area": (x1 - x0) * (y1 - y0),
                            "iscrowd": 0, **person,
                        }) + "\n")
        out.write('], "annotations": [')
        anns.close()
        with open(root / "_records" / "annotations.jsonl") as fh:
            for i, line in enumerate(fh):
                out.write(("," if i else "") + line.rstrip("\n"))
        out.write("]}\n")


def summarize(data: dict) -> str:
    """A few lines describing a dataset: frames and counted people per split and condition."""
    n_people = len(data["annotations"])
    n_ignored = sum(1 for a in data["annotations"] if a.get("ignore"))
    return (f"{len(data['images'])} frames, {n_people} people boxes ({n_ignored} ignored)\n"
            + format_statistics(data))
