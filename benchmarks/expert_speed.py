"""Forward time of each expert per 640x480 frame, backbone and region head separately, the
backbone's achieved GFLOP/s next to this machine's matrix-multiply GFLOP/s, and training speed.

    .venv/bin/python benchmarks/expert_speed.py                # 2 CPU threads (the default)
    .venv/bin/python benchmarks/expert_speed.py --threads 4 --device cuda

The region head scores the default sliding windows of a 640x480 frame in one call, which
takes the head's separable path (the first layer computed once per feature-map cell,
`FastRCNNHead.DEDUP_MIN_REGIONS`); for a head with one hidden FC layer on RoI Align maps
(`FastRCNNHead.scores_without_maps`) the call is `FastRCNNHead.window_scores`, no window's
pooled maps, which is what `adafuse evaluate` runs on every window (it then pools the few
candidates; not timed here). ``--chunk N`` splits the windows into calls of N regions of the
head's `forward` instead, and N of at most that threshold measures the generic path (pool
every region, then the layers), whose pooled maps would otherwise not fit at once.
FLOPs are counted by `torch.utils.flop_counter.FlopCounterMode` (multiply-add =
2 FLOPs; convolutions and matrix products only). Training speed: full steps (2 images, 128
regions, forward, backward, SGD) on random images with 3 people each. Timing is the median of
``--repeats`` runs after one warm-up run. Prints a table; nothing is asserted.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from adafuse.data.loader import Batch
from adafuse.engine.train_expert import build_proposals, build_train_config, training_step
from adafuse.models import ARCHITECTURES, build_expert
from adafuse.ops import RegionSampler, SlidingWindowProposals


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _median_time(fn, repeats: int, device: torch.device) -> float:
    fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def matmul_gflops(device: torch.device, n: int = 2048, repeats: int = 5) -> float:
    """float32 n x n matrix product throughput (2 n^3 FLOPs per product)."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    t = _median_time(lambda: a @ b, repeats, device)
    return 2 * n**3 / t / 1e9


def _flops(fn) -> float:
    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


@torch.no_grad()
def forward_times(arch: str, device: torch.device, repeats: int, chunk: int) -> dict[str, float]:
    model = build_expert(arch).to(device).eval()
    image = (torch.randn(1, 3, 480, 640) * 64).to(device)
    proposals = SlidingWindowProposals()((480, 640)).to(device)
    fmap = model.backbone(image)

    def head() -> None:
        if not chunk and model.head.scores_without_maps:
            torch.softmax(model.head.window_scores(fmap, [proposals])[0], dim=1)
            return
        for part in torch.split(proposals, chunk or len(proposals)):
            out = model.head(fmap, [part])
            torch.softmax(out.class_logits, dim=1)

    t_backbone = _median_time(lambda: model.backbone(image), repeats, device)
    t_head = _median_time(head, repeats, device)
    f_backbone = _flops(lambda: model.backbone(image))
    f_head = _flops(head)
    return {"proposals": float(len(proposals)), "backbone_s": t_backbone, "head_s": t_head,
            "backbone_gflop": f_backbone / 1e9, "head_gflop": f_head / 1e9,
            "backbone_gflops": f_backbone / t_backbone / 1e9,
            "head_gflops": f_head / t_head / 1e9}


def training_images_per_second(arch: str, size: tuple[int, int], device: torch.device,
                               steps: int) -> float:
    h, w = size
    cfg = build_train_config(data=".", modality="rgb", arch=arch, out=".")
    torch.manual_seed(0)
    model = build_expert(arch).to(device).train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-6, momentum=0.9)
    proposals = build_proposals(cfg, h)
    sampler = RegionSampler()
    gen = torch.Generator().manual_seed(0)
    people = torch.tensor([[0.1, 0.2, 0.2, 0.8], [0.4, 0.3, 0.47, 0.6], [0.7, 0.1, 0.9, 0.9]])
    boxes = people * torch.tensor([w, h, w, h], dtype=torch.float32)
    batch = Batch(images=torch.randn(2, 3, h, w) * 64, boxes=[boxes, boxes],
                  ignore=[torch.zeros(3, dtype=torch.bool)] * 2, distances=[torch.ones(3)] * 2,
                  image_ids=[0, 1], conditions=["x", "x"], sizes=[(h, w)] * 2,
                  scales=[(1.0, 1.0)] * 2)

    def step() -> None:
        loss, _, _ = training_step(model, batch, proposals, sampler, gen, device)
        opt.zero_grad()
        loss.total.backward()
        opt.step()

    return 2.0 / _median_time(step, steps, device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per measurement")
    parser.add_argument("--chunk", type=int, default=0,
                        help="regions per head call (0: all at once, the separable path)")
    parser.add_argument("--train-steps", type=int, default=3,
                        help="timed training steps (0: no training measurement)")
    parser.add_argument("--arch", nargs="*", default=list(ARCHITECTURES),
                        help="architectures to measure")
    args = parser.parse_args()
    if args.train_steps < 0 or args.chunk < 0 or args.repeats < 1 or args.threads < 1:
        parser.error("--train-steps and --chunk must be 0 or more, --repeats and --threads "
                     "1 or more")
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, device {device}, {torch.get_num_threads()} threads")
    mm = matmul_gflops(device)
    print(f"matrix multiply (2048^2 float32): {mm:.1f} GFLOP/s")
    print(f"{'expert':15s} {'regions':>7s} {'backbone':>10s} {'GFLOP':>6s} {'GFLOP/s':>8s} "
          f"{'% of mm':>7s} {'head':>9s} {'GFLOP':>6s} {'GFLOP/s':>8s} {'frame':>9s}")
    for arch in args.arch:
        r = forward_times(arch, device, args.repeats, args.chunk)
        print(f"{arch:15s} {int(r['proposals']):7d} {1000 * r['backbone_s']:8.1f}ms "
              f"{r['backbone_gflop']:6.2f} {r['backbone_gflops']:8.1f} "
              f"{100 * r['backbone_gflops'] / mm:6.0f}% {1000 * r['head_s']:7.1f}ms "
              f"{r['head_gflop']:6.2f} {r['head_gflops']:8.1f} "
              f"{1000 * (r['backbone_s'] + r['head_s']):7.1f}ms")
    if args.train_steps <= 0:
        return
    print("training (2 images, 128 regions per step, forward + backward + SGD):")
    for arch in args.arch:
        for size in ((480, 640), (240, 320)):
            ips = training_images_per_second(arch, size, device, args.train_steps)
            print(f"  {arch:15s} {size[1]}x{size[0]}: {ips:6.2f} images/s")


if __name__ == "__main__":
    main()
