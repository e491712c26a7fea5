"""``adafuse benchmark``: train (or reuse) every expert and fusion of the paper's Table III,
evaluate them all on the test split, and hand the reports to `adafuse.engine.bench_report`.

The plan, for each seed and architecture (``BENCH/runs/seed<S>/<arch>/``):

* one expert per modality of ``modalities`` (``rgb``, ``depth``, ``flow``), unless
  ``given_experts`` names a finished run for it (then that run is used as it is);
* for every fusion set, the prefixes of ``modalities`` with two or more members (rgb, depth,
  flow -> RGB-D and RGB-D-OF): channel fusion (one expert on the stacked channels, where the
  modality registry has that stack), ``mode`` (MoDE), ``late`` and ``average``; switching is
  the trained MoDE gate used hard, reported by the evaluation at no training cost.

Seeds vary the training (weight initialisation, sample order), not the data: the paper's five
random splits of RGB-D People have no counterpart in a generated dataset with fixed sequences.

Runs are independent processes (``jobs`` at a time, the CPU threads shared out between them:
two one-thread trainings on two cores beat one two-thread training by about 5x, measured in
docs/results.md). A run folder that already holds a finished run with the same settings is
reused, one with a checkpoint of the same settings is resumed, and one with other settings is
an error (nothing the user trained is overwritten).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from adafuse.core.device import cpu_threads, set_cpu_threads
from adafuse.core.errors import AdafuseError
from adafuse.core.files import write_json
from adafuse.core.settings import settings_diff
from adafuse.data.modalities import MODALITIES
from adafuse.engine.caltech import CaltechProtocol, protocol_record
from adafuse.engine.common import ADDED_SETTINGS
from adafuse.engine.evaluate import evaluate_runs
from adafuse.engine.train_expert import (
    ARCH_SOLVER_DEFAULTS,
    AUGMENTATION_OFF,
    build_train_config,
    train_expert,
)
from adafuse.engine.train_fusion import build_fusion_config, train_fusion

__all__ = ["FUSION_OPTIMIZERS", "FUSION_OPTIMIZER_LR", "BenchmarkConfig", "BenchmarkResult",
           "Job", "fusion_sets", "plan_jobs", "run_benchmark", "set_name", "stage2_settings"]

# Short names of the modalities in the paper's tables.
MODALITY_LABELS = {"rgb": "RGB", "depth": "D", "flow": "OF"}
FUSION_TRAINED = ("mode", "late")
# Settings that do not change what a run learns: a finished run with other values is reused.
_NOT_LEARNED = {"out", "progress", "device", "workers", "checkpoint_every", "log_every",
                "val_every", "max_eval_images", "test_eval"}
_PATH_KEYS = {"data", "experts"}
# How a run is trained, not what it is: a run of 0 steps (average) learns nothing, so a finished
# one stays valid when the planned solver changes.
_SOLVER_KEYS = {"optimizer", "lr", "momentum", "weight_decay", "lr_step", "lr_gamma",
                "relu_dropout", "fc_dropout", "sensor_dropout", "hard_negative_fraction",
                "train_split"}


# Stage 2's learning rate per optimizer when none is given: 0.005 for SGD (at the paper's
# 0.001 the gate barely leaves uniform in the benchmark's 1500 steps), 0.001 for AdamW.
FUSION_OPTIMIZER_LR = {"sgd": 0.005, "adamw": 0.001}
# Each trained fusion's stage-2 optimizer unless one is given for all: the measured best of
# each on the RoI Align experts (docs/results.md): MoDE 77.0 with AdamW against 73.6 with SGD;
# late fusion 74.2 with SGD and 43.0 with AdamW (its classifier overfits the val frames).
FUSION_OPTIMIZERS = {"mode": "adamw", "late": "sgd"}


@dataclass(frozen=True)
class BenchmarkConfig:
    """What `run_benchmark` trains and evaluates (written to BENCH/benchmark.json)."""

    data: str
    out: str
    seeds: int = 1
    recipe: str = "default"  # the experts' (train-expert --recipe)
    archs: tuple[str, ...] = ("cifarnet-bn-align",)  # the default recipe's
    modalities: tuple[str, ...] = ("rgb", "depth", "flow")
    expert_iters: int = 2000
    fusion_iters: int = 1500
    expert_lr: float | None = None  # None: the recipe's
    # Stage 2 is 1500 steps here, not the paper's 2500-10000 of SGD at 0.001: with SGD the
    # gate barely leaves uniform in 400 steps at 0.001 (format-1 data: MoDE AP 7.1 at 0.001,
    # 10.7 at 0.005), and on v2 1500 steps beat 400 (MoDE 64.2 against 61.2).
    # None: each method's `FUSION_OPTIMIZERS` entry at its `FUSION_OPTIMIZER_LR`.
    fusion_lr: float | None = None
    fusion_optimizer: str | None = None  # train-fusion --optimizer for both, or None
    # train-fusion --expert-cache for both (faster stage 2, dropout on the maps only)
    expert_cache: bool = False
    scale: float = 1.0
    jobs: int = 2
    # CPU threads (torch and OpenCV) of each training job and of the evaluation; None: the
    # machine's cores divided by `jobs` for training, all of them for the evaluation, which
    # runs alone after it (on a machine shared with other work, fewer is faster)
    threads: int | None = None
    channel_fusion: bool = True
    augment: bool = True  # the experts' training augmentation (train-expert's defaults)
    # train-expert --flow-method of the experts that read optical flow (others ignore flow)
    flow_method: str = "auto"
    val_images: int = 40  # frames of each run's final validation (its log's val_ap)
    max_test_images: int | None = None
    # (modality, run folder) pairs: experts trained elsewhere (e.g. the shipped models, or
    # the user's own train-expert runs), used as they are instead of being trained; a stacked
    # modality ("rgb+depth") stands for that channel fusion. One training seed only.
    given_experts: tuple[tuple[str, str], ...] = ()
    # The evaluation's matching: None, adafuse's (the paper's); or a Caltech toolbox protocol's
    # record (`adafuse.engine.caltech.protocol_record`), e.g. for KAIST miss rates.
    protocol: dict[str, Any] | None = None
    device: str = "auto"
    progress: bool = True

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Job:
    """One training run of the plan."""

    name: str  # e.g. seed0/cifarnet/mode-rgbd (also its folder under BENCH/runs)
    kind: str  # "expert" or "fusion"
    settings: dict[str, Any]  # keyword arguments of build_train_config / build_fusion_config
    needs: tuple[str, ...] = ()  # names of jobs that must finish first
    iters: int = 0

    @property
    def run_dir(self) -> Path:
        return Path(self.settings["out"])


@dataclass
class BenchmarkResult:
    """Paths and bookkeeping of a finished benchmark."""

    config: BenchmarkConfig
    groups: list[dict[str, Any]]  # seed, arch, runs (relative to out), eval report path
    reports: dict[str, dict[str, Any]]  # group key -> evaluate_runs report
    trained: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)


def set_name(modalities: Sequence[str]) -> str:
    """('rgb', 'depth', 'flow') -> 'RGB-D-OF' (the paper's input names)."""
    return "-".join(MODALITY_LABELS.get(m, m) for m in modalities)


def _set_tag(modalities: Sequence[str]) -> str:
    return set_name(modalities).lower().replace("-", "")


def fusion_sets(modalities: Sequence[str]) -> list[tuple[str, ...]]:
    """The prefixes of ``modalities`` with at least two members: (rgb, depth, flow) ->
    [(rgb, depth), (rgb, depth, flow)]."""
    return [tuple(modalities[:k]) for k in range(2, len(modalities) + 1)]


def stage2_settings(cfg: BenchmarkConfig, method: str) -> dict[str, Any]:
    """train-fusion's optimizer, lr (see `FUSION_OPTIMIZERS`) and expert cache for ``method``
    under ``cfg``."""
    optimizer = cfg.fusion_optimizer or FUSION_OPTIMIZERS.get(method, "sgd")
    return {"optimizer": optimizer, "lr": cfg.fusion_lr or FUSION_OPTIMIZER_LR[optimizer],
            "expert_cache": cfg.expert_cache}


def plan_jobs(cfg: BenchmarkConfig) -> tuple[list[Job], list[dict[str, Any]]]:
    """The training jobs and the evaluation groups (one per seed and architecture: the runs
    evaluated together, paths relative to ``cfg.out``)."""
    if len(set(cfg.modalities)) != len(cfg.modalities) or not cfg.modalities:
        raise AdafuseError(f"--modalities must name distinct modalities, got {cfg.modalities}")
    for m in cfg.modalities:
        if m not in MODALITIES or "+" in m:
            raise AdafuseError(f"--modalities: {m!r} is not a single modality; choose from "
                               f"{', '.join(k for k in MODALITIES if '+' not in k)}")
    for arch in cfg.archs:
        if arch not in ARCH_SOLVER_DEFAULTS:
            raise AdafuseError(f"--archs: unknown architecture {arch!r}; choose from "
                               f"{', '.join(ARCH_SOLVER_DEFAULTS)}")
    # Absolute: fusion runs record their experts' folders, and a relative --out would tie
    # them to the directory the benchmark was started from.
    root = Path(cfg.out).resolve()
    data = str(Path(cfg.data).resolve())
    given = {m: str(Path(run).resolve()) for m, run in cfg.given_experts}
    if len(given) != len(cfg.given_experts):
        raise AdafuseError("given experts repeat a modality: "
                           + ", ".join(m for m, _ in cfg.given_experts))
    if given and cfg.seeds != 1:
        raise AdafuseError("given experts are one training seed; use --seeds 1 with them")
    for m, run in given.items():
        if not (Path(run) / "model.safetensors").is_file():
            raise AdafuseError(f"{run}: not a finished train-expert run (no "
                               f"model.safetensors); given as the {m} expert")
        try:
            run_cfg = json.loads((Path(run) / "config.json").read_text())
        except (OSError, ValueError) as exc:
            raise AdafuseError(f"{run}/config.json: cannot read the run config ({exc})"
                               ) from None
        if run_cfg.get("modality") != m:
            raise AdafuseError(f"{run}: an expert on {run_cfg.get('modality')!r}, given as the "
                               f"{m} expert")
        # The benchmark's groups are named by architecture: a given expert must be of it.
        if tuple(cfg.archs) != (run_cfg.get("arch"),):
            raise AdafuseError(f"{run}: a {run_cfg.get('arch')} expert, but the benchmark's "
                               f"architectures are {', '.join(cfg.archs)}; pass --archs "
                               f"{run_cfg.get('arch')}")
    common = {"data": data, "device": cfg.device, "progress": False, "test_eval": False,
              "val_every": 0, "max_eval_images": cfg.val_images}
    no_augment = {} if cfg.augment else AUGMENTATION_OFF
    jobs: list[Job] = []
    groups = []
    for seed in range(cfg.seeds):
        for arch in cfg.archs:
            base = f"seed{seed}/{arch}"
            group: list[str] = []

            def expert(tag: str, modality: str, base: str = base, seed: int = seed,
                       arch: str = arch, group: list[str] = group) -> str:
                if modality in given:  # trained elsewhere: evaluated, not trained
                    group.append(given[modality])
                    return given[modality]
                name = f"{base}/{tag}"
                # Only flow experts carry the flow method, so that an RGB or depth expert
                # stays reusable (the same settings) whichever method the flow one uses.
                flow = ({"flow_method": cfg.flow_method} if "flow" in modality.split("+")
                        else {})
                jobs.append(Job(name=name, kind="expert", iters=cfg.expert_iters, settings={
                    **common, "modality": modality, "arch": arch, "seed": seed,
                    "recipe": cfg.recipe, "out": str(root / "runs" / name),
                    "iters": cfg.expert_iters, "lr": cfg.expert_lr, "scale": cfg.scale,
                    **flow, **no_augment}))
                group.append(f"runs/{name}")
                return name

            single = {m: expert(m, m) for m in cfg.modalities}
            for mods in fusion_sets(cfg.modalities):
                tag = _set_tag(mods)
                stacked = "+".join(mods)
                if cfg.channel_fusion and stacked in MODALITIES:
                    expert(f"channel-{tag}", stacked)
                for method in (*FUSION_TRAINED, "average"):
                    name = f"{base}/{method}-{tag}"
                    iters = cfg.fusion_iters if method in FUSION_TRAINED else 0
                    jobs.append(Job(name=name, kind="fusion", iters=iters,
                                    needs=tuple(single[m] for m in mods if m not in given),
                                    settings={
                        **common, "method": method, "seed": seed, "iters": iters,
                        # root / an absolute path (a given expert) is that path
                        "experts": [str(root / "runs" / single[m]) for m in mods],
                        "out": str(root / "runs" / name),
                        **stage2_settings(cfg, method)}))
                    group.append(f"runs/{name}")
            groups.append({"seed": seed, "arch": arch, "runs": group,
                           "report": f"eval/seed{seed}-{arch}.json"})
    return jobs, groups


def _run_state(job: Job, planned: dict[str, Any]) -> str:
    """'new', 'done' (same settings, finished), or 'resume' (same settings, checkpoint);
    AdafuseError when the folder holds a run with other settings."""
    run_dir = job.run_dir
    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        if run_dir.exists() and any(p.name != "train.log" for p in run_dir.iterdir()):
            raise AdafuseError(f"{run_dir}: exists and is not a run folder; move it away or "
                               "choose another --out")
        return "new"
    try:
        saved = json.loads(cfg_path.read_text())
    except ValueError as exc:
        raise AdafuseError(f"{cfg_path}: unreadable run config ({exc})") from None
    ignore = _NOT_LEARNED | _SOLVER_KEYS if job.iters == 0 else _NOT_LEARNED
    diff = settings_diff(saved, planned, ignore=ignore, path_keys=_PATH_KEYS,
                         defaults=ADDED_SETTINGS)
    if diff:
        details = ", ".join(f"{k}: {saved.get(k)!r} here, {planned[k]!r} planned" for k in diff)
        raise AdafuseError(f"{run_dir}: holds a run with other settings ({details}); choose "
                           "another --out or move that folder away")
    summary = run_dir / "summary.json"
    if summary.is_file() and (run_dir / "model.safetensors").is_file():
        step = json.loads(summary.read_text()).get("step")
        if step == job.iters or job.iters == 0:
            return "done"
    return "resume" if (run_dir / "checkpoint.safetensors").is_file() else "new"


def _planned_config(job: Job) -> dict[str, Any]:
    if job.kind == "expert":
        return build_train_config(**job.settings).to_dict()
    return build_fusion_config(**job.settings).to_dict()


def _job_main(kind: str, settings: dict[str, Any], resume: bool, threads: int,
              conn: Any) -> None:
    """Entry point of a job process: train one run with ``threads`` CPU threads and send
    ("ok", seconds) or ("error", message) through ``conn``. What the run prints goes to
    RUN_DIR/train.log, not through the parent's progress bar."""
    set_cpu_threads(threads)
    start = time.perf_counter()
    run_dir = Path(settings["out"])
    run_dir.mkdir(parents=True, exist_ok=True)
    try:
        with open(run_dir / "train.log", "a") as fh, contextlib.redirect_stdout(fh), \
                contextlib.redirect_stderr(fh):
            # Speeds in the log mean little without the threads they ran on.
            print(f"benchmark job: {threads} CPU thread{'s' if threads > 1 else ''}", flush=True)
            if kind == "expert":
                train_expert(build_train_config(**settings), resume=resume)
            else:
                train_fusion(build_fusion_config(**settings), resume=resume)
    except Exception as exc:  # reported by the parent with the run's name
        detail = str(exc) if isinstance(exc, AdafuseError) else repr(exc)
        conn.send(("error", f"{detail} (log: {run_dir / 'train.log'})"))
        return
    conn.send(("ok", time.perf_counter() - start))


def _logged_step(run_dir: Path) -> int:
    """The last step in ``run_dir/log.csv`` (0 if none yet)."""
    try:
        with open(run_dir / "log.csv", "rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(0, fh.tell() - 512))
            last = fh.read().decode(errors="replace").strip().splitlines()[-1]
        return int(last.split(",", 1)[0])
    except (OSError, IndexError, ValueError):
        return 0


def _train_all(jobs: list[Job], states: dict[str, str], workers: int, threads: int,
               progress: bool, log: Callable[[str], None]) -> dict[str, float]:
    """Run the jobs that are not done, dependencies first, ``workers`` processes at a time,
    with one progress bar over all their training steps. An error or an interrupt stops the
    running processes (their last checkpoints stay; a rerun resumes them)."""
    from multiprocessing.connection import wait

    from tqdm import tqdm

    todo = {j.name: j for j in jobs if states[j.name] != "done"}
    done = {j.name for j in jobs if states[j.name] == "done"}
    seconds: dict[str, float] = {}
    if not todo:
        return seconds
    bar = tqdm(total=sum(max(j.iters, 1) for j in todo.values()), desc="training",
               unit="step", disable=not progress, dynamic_ncols=True)
    finished_steps = 0

    def say(message: str) -> None:
        if progress and log is print:
            bar.write(message)  # above the bar, not glued to its line
        else:
            log(message)

    ctx = multiprocessing.get_context("spawn")  # no forked torch/OpenMP state in children
    running: dict[Any, tuple[Job, Any]] = {}  # connection -> (job, process)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous_sigterm = (signal.signal(signal.SIGTERM, _raise_system_exit) if in_main_thread
                        else None)
    try:
        while todo or running:
            for name in [n for n, j in todo.items() if all(d in done for d in j.needs)]:
                if len(running) >= workers:
                    break
                job = todo.pop(name)
                receive, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_job_main, name=job.name, args=(
                    job.kind, job.settings, states[name] == "resume", threads, send))
                proc.start()
                send.close()
                running[receive] = (job, proc)
                say(f"started {name} ({job.iters} steps)")
            if not running:
                raise AdafuseError(f"cannot schedule {', '.join(todo)}: a needed run is "
                                   "missing")
            for conn in wait(list(running), timeout=2.0):
                job, proc = running.pop(conn)
                try:
                    status, value = conn.recv()
                except EOFError:
                    status, value = "error", (f"the process died (exit code {proc.exitcode};"
                                              f" log: {job.run_dir / 'train.log'})")
                proc.join()
                if status != "ok":
                    raise AdafuseError(f"training {job.name} failed: {value}")
                seconds[job.name] = float(value)
                done.add(job.name)
                finished_steps += max(job.iters, 1)
                say(f"finished {job.name} in {seconds[job.name]:.0f} s")
            live = sum(min(_logged_step(j.run_dir), j.iters) for j, _ in running.values())
            bar.n = finished_steps + live
            bar.set_postfix_str(", ".join(j.name.rsplit("/", 1)[-1]
                                          for j, _ in running.values()))
            bar.refresh()
    finally:
        for _job, proc in running.values():
            proc.terminate()
        for _job, proc in running.values():
            proc.join()
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous_sigterm)
        bar.close()
    return seconds


def _raise_system_exit(signum: int, _frame: Any) -> None:
    # SIGTERM would end the parent without cleanup and leave the training processes running.
    raise SystemExit(128 + signum)


def _group_fingerprint(root: Path, runs: Sequence[str]) -> str:
    """Changes when any run of the group is retrained (its summary holds the weights' hash)."""
    h = hashlib.sha256()
    for r in runs:
        summary = root / r / "summary.json"
        h.update(r.encode())
        h.update(summary.read_bytes() if summary.is_file() else b"-")
    return h.hexdigest()


def run_benchmark(cfg: BenchmarkConfig, *, log: Callable[[str], None] = print
                  ) -> BenchmarkResult:
    """Train what is missing, evaluate every group on the test split (reusing an evaluation
    whose runs did not change), write BENCH/benchmark.json; returns the reports."""
    root = Path(cfg.out)
    if not (Path(cfg.data) / "annotations.json").is_file():
        raise AdafuseError(f"{cfg.data}: no annotations.json (make a dataset with `adafuse "
                           "synth` or `adafuse convert`)")
    jobs, groups = plan_jobs(cfg)
    states = {j.name: _run_state(j, _planned_config(j)) for j in jobs}
    reused = [n for n, s in states.items() if s == "done"]
    if reused:
        log(f"reusing {len(reused)} finished runs with the same settings")
    workers = max(1, min(cfg.jobs, len(jobs)))
    threads = cfg.threads or max(1, (os.cpu_count() or 1) // workers)
    root.mkdir(parents=True, exist_ok=True)
    timings = {"train": time.perf_counter()}
    seconds = _train_all(jobs, states, workers, threads, cfg.progress, log)
    timings["train"] = time.perf_counter() - timings["train"]
    timings["evaluate"] = time.perf_counter()
    protocol = CaltechProtocol.from_record(cfg.protocol)
    with cpu_threads(cfg.threads):
        reports = _evaluate_groups(cfg, root, groups, protocol, log)
    timings["evaluate"] = time.perf_counter() - timings["evaluate"]
    write_json(root / "benchmark.json", {
        **cfg.to_dict(), "data": str(Path(cfg.data).resolve()), "groups": groups,
        "train_seconds": seconds})
    return BenchmarkResult(config=cfg, groups=groups, reports=reports,
                           trained=sorted(seconds), reused=reused, seconds=timings)


def _evaluate_groups(cfg: BenchmarkConfig, root: Path, groups: list[dict[str, Any]],
                     protocol: CaltechProtocol | None, log: Callable[[str], None]
                     ) -> dict[str, dict[str, Any]]:
    """Evaluate every group on the test split, reusing a report whose runs, frame count and
    protocol did not change; returns {"seed<S>/<arch>": report}."""
    reports: dict[str, dict[str, Any]] = {}
    for g in groups:
        key = f"seed{g['seed']}/{g['arch']}"
        path = root / g["report"]
        fingerprint = _group_fingerprint(root, g["runs"])
        if path.is_file():
            old = json.loads(path.read_text())
            if (old.get("fingerprint") == fingerprint
                    and old.get("max_images") == cfg.max_test_images
                    and old.get("protocol", {"protocol": "adafuse"}) == protocol_record(protocol)):
                log(f"reusing the evaluation of {key} ({path})")
                reports[key] = old
                continue
        log(f"evaluating {key} on the test split")
        report, frames = evaluate_runs([root / r for r in g["runs"]], data=cfg.data,
                                       split="test", device=cfg.device,
                                       max_images=cfg.max_test_images,
                                       progress=cfg.progress, box_variant=False,
                                       protocol=protocol)
        report.update(fingerprint=fingerprint, max_images=cfg.max_test_images, scale=cfg.scale)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path.with_suffix(".frames.json"), frames)
        write_json(path, report)
        reports[key] = report
    return reports
