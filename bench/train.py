"""Training benchmark: steps/s of the ``cpu`` and ``paper`` configs and the
projection's forward + backward time, each against a plain reference
implementation measured in the same run, with FLOP and byte counts and the
distance from the floor they give.

    .venv/bin/python bench/train.py [--device cpu|cuda] [--configs cpu,paper]
                                    [--steps 3] [--threads N] [--json OUT.json]

What is measured (synthetic inputs of the right shapes, no dataset needed;
stage 2, where every part trains, which is the dearer stage):

- ``projection``: :func:`s3d_model.project_silhouette` forward + backward
  (gradients to the voxels and to R) at each config's batch, silhouette size
  and depth samples, against ``reference_projection`` below: a per-image
  Python loop that computes each sample's trilinear interpolation by hand
  (8 corner gathers, weights, sum; no ``grid_sample``).  The two agree to
  1e-5 (checked, printed).
- ``train step``: one optimiser step of ``s3d_model.losses.silhouette_loss``
  (encoder, pose head, decoder, hypothesis scoring, projection, Adam),
  against the same step done as a per-image loop (batch of 1 per forward
  and backward, gradients accumulated, one Adam step): the naive way.

FLOPs per step: the network's convolutions and matrix products counted by
``torch.utils.flop_counter.FlopCounterMode`` over forward + backward (the
projection's ``grid_sample`` is not counted by it), plus the projection
counted analytically: per trilinear sample PROJ_FLOPS_FWD (ray point 6,
un-normalise 6, floor/fractions 9, 8 corner weights 16, weighted sum 16 ~ 50)
and PROJ_FLOPS_BWD (~90: 8 scatter-adds into the voxel gradient, 3 x 8
weight-products for the coordinate gradient, chain to s, d, R) for the
gradient projection, forward only for the M hypotheses scored without
gradients.  Bytes per step (a floor, each tensor moved once through DRAM):
parameters 40 B each (read in forward and backward, gradient written, Adam
reads p, g, m, v and writes p, m, v), every module output 16 B per element
(written, read by backward, its gradient written and read), and the
projection's materialised sample grids, PROJ_BYTES per sample (12 B points
written and read, 4 B occupancy written and read; the voxel corners come
from cache: a 32^3 float grid is 128 KiB).

Peaks: for CPU the nominal FP32 peak from the core count, the base clock
(``BogoMIPS / 2``, the TSC rate on x86) and FLOPs per cycle per core from
the ISA (AVX-512/AVX2 with 2 FMA pipes of 256 bits: 32; AVX-512 with 2 x 512
bits: 64; the AMD EPYC Zen 4 here executes AVX-512 as 2 x 256 bits, so 32),
and the measured ceilings of the same run: a 2048^2 float32 matrix product
(FLOP/s) and a 64 MiB tensor copy (bytes/s), each the best of 3.  The cores
boost above the base clock (a single-thread matmul has been measured at 93
GFLOP/s, above the 83 nominal at 2.6 GHz), so the FLOP ceiling used is the
higher of the nominal peak and the measured matmul.  For CUDA, the measured
ceilings (and the nominal non-tensor-core FP32 of known cards).  The floor
of a step is max(FLOPs / FLOP ceiling, bytes / bandwidth); the table prints
measured time / floor ("x floor") and the FLOP/s achieved as a share of the
measured matmul and of the nominal peak.  Times are the fastest of
``--steps`` runs, ours and the reference alternating (the machine's cores
are shared, so medians wander with other people's load).
Tests never assert on these timings.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from s3d_model.config import preset  # noqa: E402
from s3d_model.network import build_model  # noqa: E402
from s3d_model.projection import (extrinsics, intrinsics, pixel_rays,  # noqa: E402
                                  project_silhouette, _cube_interval)

PROJ_FLOPS_FWD = 50
PROJ_FLOPS_BWD = 90
PROJ_BYTES = 32
NOMINAL_CUDA_FP32 = {"H100": 67e12, "H200": 67e12, "A100": 19.5e12}


# --------------------------------------------------------------------------- helpers

def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device, repeats, warmup=1):
    """Fastest seconds of ``fn()`` over ``repeats`` runs after ``warmup`` (the
    least disturbed run: this machine's cores are shared)."""
    return timed_pair(fn, None, device, repeats, warmup)[0]


def timed_pair(a, b, device, repeats, warmup=1):
    """Fastest seconds of ``a()`` and of ``b()`` (None: skipped), run
    alternately ``repeats`` times each after ``warmup``, so that both see the
    same load on a shared machine.  Also the medians."""
    fns = [f for f in (a, b) if f is not None]
    for _ in range(warmup):
        for f in fns:
            f()
    sync(device)
    times = [[] for _ in fns]
    for _ in range(repeats):
        for f, ts in zip(fns, times):
            t0 = time.perf_counter()
            f()
            sync(device)
            ts.append(time.perf_counter() - t0)
    best = [min(ts) for ts in times] + [None] * (2 - len(fns))
    med = [statistics.median(ts) for ts in times] + [None] * (2 - len(fns))
    return best[0], best[1], med[0], med[1]


def cpu_nominal_peak():
    """(FLOP/s, text) of the nominal FP32 peak of the CPUs torch uses."""
    flags, bogomips, model = set(), None, platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
            elif line.startswith("bogomips") and bogomips is None:
                bogomips = float(line.split(":", 1)[1])
            elif line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
    except OSError:
        pass
    cores = torch.get_num_threads()
    ghz = (bogomips / 2 / 1000) if bogomips else 2.0
    amd = "AMD" in model.upper()
    if "avx512f" in flags and not amd:
        per_cycle, isa = 64, "AVX-512, 2 FMA x 16 lanes"
    elif "avx2" in flags and "fma" in flags:
        per_cycle, isa = 32, ("AVX-512 on 2 x 256-bit FMA pipes" if "avx512f" in flags
                              else "AVX2, 2 FMA x 8 lanes")
    else:
        per_cycle, isa = 8, "SSE"
    peak = cores * ghz * 1e9 * per_cycle
    return peak, (f"{model}: {cores} threads x {ghz:.2f} GHz (base, BogoMIPS/2) x "
                  f"{per_cycle} FP32 FLOP/cycle ({isa}) = {peak / 1e9:.0f} GFLOP/s")


def measured_ceilings(device):
    """(FLOP/s of a float32 matmul, bytes/s of a large copy) on ``device``."""
    n = 2048 if device.type == "cpu" else 8192
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    t = timed(lambda: a @ b, device, 3)
    flops = 2 * n ** 3 / t
    m = (64 if device.type == "cpu" else 512) * 2 ** 20 // 4
    x = torch.empty(m, device=device)
    y = torch.empty_like(x)
    t = timed(lambda: y.copy_(x), device, 5)
    return flops, 2 * 4 * m / t


# --------------------------------------------------------------------------- reference projection

def reference_projection(voxels, K, R, t, image_size, depth_samples):
    """Silhouettes the plain way: one image at a time, the same rays and
    samples as project_silhouette, trilinear interpolation by hand (8 corner
    gathers with zero outside the grid), max over depth.  Differentiable
    (autograd through gathers and weights)."""
    B, N = voxels.shape[0], voxels.shape[1]
    out = []
    frac = (torch.arange(depth_samples, dtype=voxels.dtype, device=voxels.device) + 0.5) / depth_samples
    for b in range(B):
        origin, d = pixel_rays(K[b:b + 1], R[b:b + 1], t[b:b + 1], image_size)
        s_in, s_out = _cube_interval(origin, d)
        s = s_in[..., None] + (s_out - s_in)[..., None] * frac            # (1, P, S)
        pts = origin[:, None, None, :] + s[..., None] * d[:, :, None, :]  # (1, P, S, 3)
        c = (pts[0] + 0.5) * N - 0.5                                      # continuous index
        i0 = torch.floor(c.detach())
        w1 = c - i0
        w0 = 1.0 - w1
        i0 = i0.long()
        flat = voxels[b].reshape(-1)
        occ = 0.0
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    ix, iy, iz = i0[..., 0] + dx, i0[..., 1] + dy, i0[..., 2] + dz
                    valid = ((ix >= 0) & (ix < N) & (iy >= 0) & (iy < N) & (iz >= 0) & (iz < N))
                    idx = (ix.clamp(0, N - 1) * N + iy.clamp(0, N - 1)) * N + iz.clamp(0, N - 1)
                    val = flat[idx] * valid
                    wx = w1[..., 0] if dx else w0[..., 0]
                    wy = w1[..., 1] if dy else w0[..., 1]
                    wz = w1[..., 2] if dz else w0[..., 2]
                    occ = occ + val * wx * wy * wz
        out.append(occ.amax(-1).reshape(image_size, image_size))
    return torch.stack(out)


# --------------------------------------------------------------------------- inputs

def meanshape(n=32):
    """A mug-like mean shape: a hollow cylinder, values in [0, 1]."""
    g = (torch.arange(n) + 0.5) / n - 0.5
    x, y, z = torch.meshgrid(g, g, g, indexing="ij")
    r = torch.sqrt(x ** 2 + z ** 2)
    return (((r < 0.4) & (r > 0.3)) | ((r < 0.4) & (y < -0.35))).float() * (y.abs() < 0.45) * 0.8


def cameras(B, size, device, seed=0):
    gen = torch.Generator().manual_seed(seed)
    az = torch.rand(B, generator=gen) * 360
    el = torch.rand(B, generator=gen) * 40
    R, t = extrinsics(az, el, 2.0)
    K = intrinsics(size, 52.0).expand(B, 3, 3).clone()
    return K.to(device), R.to(device), t.to(device)


def synthetic_batch(cfg, device, seed=0):
    """rgb (B, 64, 64, 3) uint8 and masks (B, s, s) of the mean shape's
    silhouettes at random cameras; K scaled to silhouette_size."""
    B, size = cfg.data.batch_size, cfg.data.silhouette_size
    K, R, t = cameras(B, size, device, seed)
    V = meanshape().to(device).expand(B, -1, -1, -1)
    with torch.no_grad():
        mask = project_silhouette(V, K, R, t, size, 32)
        big = torch.nn.functional.interpolate(mask[:, None], size=64, mode="nearest")[:, 0]
    rgb = (255 * (1 - big[..., None].expand(-1, -1, -1, 3) * 0.6)).to(torch.uint8)
    return {"rgb": rgb, "mask": mask, "K": K}


# --------------------------------------------------------------------------- counts

def projection_counts(cfg, batch=None):
    """(FLOPs, bytes) of the projections of one stage-2 step."""
    d = cfg.data
    B = batch or d.batch_size
    grad_samples = B * d.silhouette_size ** 2 * d.depth_samples
    m = cfg.model.pose_hypotheses
    hyp = B * m * d.hypothesis_size ** 2 * d.hypothesis_depth_samples if m > 1 else 0
    flops = grad_samples * (PROJ_FLOPS_FWD + PROJ_FLOPS_BWD) + hyp * PROJ_FLOPS_FWD
    nbytes = grad_samples * 2 * PROJ_BYTES + hyp * PROJ_BYTES
    return flops, nbytes


def network_counts(model, loss_fn):
    """(FLOPs counted by FlopCounterMode over forward + backward, bytes:
    parameters x 40 + module outputs x 16)."""
    from torch.utils.flop_counter import FlopCounterMode

    elements = [0]

    def hook(_m, _i, out):
        if torch.is_tensor(out):
            elements[0] += out.numel()

    handles = [m.register_forward_hook(hook) for m in model.modules()
               if not list(m.children())]
    counter = FlopCounterMode(display=False)
    with counter:
        loss = loss_fn()
        loss.backward()
    for h in handles:
        h.remove()
    model.zero_grad(set_to_none=True)
    params = sum(p.numel() for p in model.parameters())
    return counter.get_total_flops(), params * 40 + elements[0] * 16, params


# --------------------------------------------------------------------------- benches

def bench_projection(cfg, device, repeats):
    d = cfg.data
    B, size, S = d.batch_size, d.silhouette_size, d.depth_samples
    K, R0, t = cameras(B, size, device, seed=1)
    V0 = meanshape().to(device).expand(B, -1, -1, -1).contiguous()
    target = torch.rand(B, size, size, device=device)

    def run(fn):
        def go():
            V = V0.clone().requires_grad_(True)
            R = R0.clone().requires_grad_(True)
            loss = ((fn(V, K, R, t, size, S) - target) ** 2).mean()
            loss.backward()
            return V.grad, R.grad
        return go

    ours = run(project_silhouette)
    ref = run(reference_projection)
    # agreement on random occupancies (no ties in the max over depth, whose
    # gradient torch splits among equal maxima)
    Vr = torch.rand(V0.shape, generator=torch.Generator().manual_seed(2)).to(device)
    with torch.no_grad():
        diff = float((project_silhouette(Vr, K, R0, t, size, S)
                      - reference_projection(Vr, K, R0, t, size, S)).abs().max())
    grads = []
    for fn in (project_silhouette, reference_projection):
        V = Vr.clone().requires_grad_(True)
        R = R0.clone().requires_grad_(True)
        ((fn(V, K, R, t, size, S) - target) ** 2).mean().backward()
        grads.append((V.grad, R.grad))
    (gv_a, gr_a), (gv_b, gr_b) = grads
    gdiff = max(float((gv_a - gv_b).abs().max() / gv_a.abs().max().clamp_min(1e-12)),
                float((gr_a - gr_b).abs().max() / gr_a.abs().max().clamp_min(1e-12)))
    t_ours, t_ref, m_ours, m_ref = timed_pair(ours, ref, device, repeats)
    samples = B * size * size * S
    flops = samples * (PROJ_FLOPS_FWD + PROJ_FLOPS_BWD)
    nbytes = samples * 2 * PROJ_BYTES
    return {"what": f"projection fwd+bwd B={B} {size}^2 x {S}", "ours_s": t_ours, "ref_s": t_ref,
            "ours_median_s": m_ours, "ref_median_s": m_ref, "flops": flops, "bytes": nbytes, "max_abs_diff": diff, "grad_rel_diff": gdiff}


def bench_step(cfg, device, repeats):
    from s3d_model.losses import silhouette_loss

    torch.manual_seed(0)
    model = build_model(cfg.model, meanshape(), (0.0, 40.0), 64).to(device)
    # a decoder that is not exactly zero (a fresh one short-cuts nothing with
    # grad enabled, but a trained one is what stage 2 sees)
    with torch.no_grad():
        model.decoder.up[-1].weight.normal_(0, 1e-3)
    groups = model.param_groups()
    opt = torch.optim.Adam([{"params": groups["encoder"], "lr": 1e-4},
                            {"params": groups["pose"], "lr": 1e-4},
                            {"params": groups["decoder"], "lr": 1e-4}])
    batch = synthetic_batch(cfg, device)
    B = cfg.data.batch_size

    def loss_of(idx):
        b = {k: v[idx] for k, v in batch.items()}
        return silhouette_loss(model, b, cfg, 2, 2.0)[0]

    def ours():
        opt.zero_grad(set_to_none=True)
        loss_of(slice(None)).backward()
        opt.step()

    def ref():  # per-image forward and backward, gradients accumulated
        opt.zero_grad(set_to_none=True)
        for i in range(B):
            (loss_of(slice(i, i + 1)) / B).backward()
        opt.step()

    net_flops, net_bytes, params = network_counts(model, lambda: loss_of(slice(None)))
    p_flops, p_bytes = projection_counts(cfg)
    t_ours, t_ref, m_ours, m_ref = timed_pair(ours, ref, device, repeats)
    return {"what": f"train step {cfg.name} (B={B}, width {cfg.model.width:g}, "
                    f"{params / 1e6:.2f} M params)",
            "ours_s": t_ours, "ref_s": t_ref, "ours_median_s": m_ours, "ref_median_s": m_ref,
            "flops": net_flops + p_flops,
            "bytes": net_bytes + p_bytes, "net_flops": net_flops, "proj_flops": p_flops}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--configs", default="cpu,paper")
    ap.add_argument("--steps", type=int, default=3, help="timed repeats per measurement")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (CPU)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("bench/train.py: --device cuda but no CUDA device is available")
    t_start = time.perf_counter()
    mm, bw = measured_ceilings(device)
    if device.type == "cpu":
        nominal, text = cpu_nominal_peak()
    else:
        name = torch.cuda.get_device_name(device)
        nominal = next((v for k, v in NOMINAL_CUDA_FP32.items() if k in name), float("nan"))
        text = f"{name}: nominal FP32 (no tensor cores) {nominal / 1e12:.0f} TFLOP/s"
    print(f"# training benchmark, torch {torch.__version__}, {device}, "
          f"{torch.get_num_threads()} threads" if device.type == "cpu" else
          f"# training benchmark, torch {torch.__version__}, {device}")
    print(f"# nominal peak: {text}")
    peak = max(mm, nominal) if math.isfinite(nominal) else mm
    print(f"# measured ceilings (best of 3): float32 matmul {mm / 1e9:.1f} GFLOP/s, "
          f"copy {bw / 1e9:.1f} GB/s; the floor uses {peak / 1e9:.0f} GFLOP/s (the higher of "
          "nominal and matmul) and the copy bandwidth")
    print("# times: fastest of --steps runs, ours and the reference alternating")
    print()
    print("| measurement | ours | reference | speed-up | GFLOP | MB | ours GFLOP/s | "
          "% of matmul | % of nominal | floor | x floor |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for name in args.configs.split(","):
        cfg = preset(name.strip())
        for fn in (bench_projection, bench_step):
            r = fn(cfg, device, args.steps)
            floor = max(r["flops"] / peak, r["bytes"] / bw)
            r.update(config=cfg.name, floor_s=floor, gflops_per_s=r["flops"] / r["ours_s"] / 1e9,
                     speedup=r["ref_s"] / r["ours_s"])
            rows.append(r)
            print(f"| {r['what']} | {r['ours_s'] * 1e3:.0f} ms | {r['ref_s'] * 1e3:.0f} ms | "
                  f"{r['speedup']:.1f}x | {r['flops'] / 1e9:.2f} | {r['bytes'] / 1e6:.0f} | "
                  f"{r['gflops_per_s']:.1f} | {100 * r['flops'] / r['ours_s'] / mm:.0f}% | "
                  f"{100 * r['flops'] / r['ours_s'] / nominal:.0f}% | "
                  f"{floor * 1e3:.0f} ms | {r['ours_s'] / floor:.1f} |", flush=True)
            if "max_abs_diff" in r:
                print(f"|  (reference agrees: max |diff| {r['max_abs_diff']:.1e}, gradients "
                      f"rel. {r['grad_rel_diff']:.1e}) | | | | | | | | | | |")
    steps = [r for r in rows if "net_flops" in r]
    print()
    for r in steps:
        print(f"# {r['config']}: {1 / r['ours_s']:.2f} steps/s (reference loop "
              f"{1 / r['ref_s']:.2f}); network {r['net_flops'] / 1e9:.2f} GFLOP + projection "
              f"{r['proj_flops'] / 1e9:.2f} GFLOP per step")
    print(f"# bench took {time.perf_counter() - t_start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({"device": str(device), "matmul_flops": mm,
                                         "copy_bytes_per_s": bw, "nominal_flops": nominal,
                                         "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
