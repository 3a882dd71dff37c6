"""Renderer speed: forward and forward+backward median ms of the PyTorch reference and the compiled
CPU kernel on a furnished room seen from inside, with the kernel's per-phase split.

    .venv/bin/python benchmarks/render.py                # the full table
    .venv/bin/python benchmarks/render.py --res 320x240 --n 20000
    .venv/bin/python benchmarks/render.py --against HEAD~1 --res 320x240 --n 20000

--against REV builds the kernel of git revision REV as well and times the two one after the other (A B, then
B A, ...) with the same inputs, calling each kernel's forward and backward directly (the mapping case with
the pose's gradient, fixed random output gradients): per phase, each one's median and the median of the
paired ratios, and whether the two gave the same bytes. On a shared machine whose speed drifts by a third
within a minute, only such a paired ratio says what a change bought.

The backward is the mapping case (gradients of every splat parameter and of τ). Glue is the wall
time of a forward+backward not spent inside the kernel's phases (autograd, tensor allocation, the
τ exponential, the loss). The speed-up compares medians.
Timings are wall-clock medians with the minimum in brackets (the phase split is per-phase minima):
on a shared machine, read them together with the load average printed.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import time
from pathlib import Path

import _checkout  # noqa: E402,F401  (the checkout first on the import path, this folder last)

import torch  # noqa: E402

from slam.render import Camera, Splats, build, render  # noqa: E402
from slam.render.cpu import _CONSTANTS  # noqa: E402
from slam.render.reference import project  # noqa: E402
from slam.render.scenes import room_camera, room_scene  # noqa: E402

PHASES = ("projection", "binning", "raster fwd", "raster bwd", "splat bwd")


def _leaves(s: Splats) -> Splats:
    return Splats(*(t.detach().clone().requires_grad_(True) for t in (s.means, s.quats, s.scales, s.colors, s.opacities)))


def _time(fn, repeats: int) -> tuple[float, float]:
    """Median and minimum ms; on a shared machine the minimum is the closer to an idle machine."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), min(times)


def _forward(s, cam, backend):
    def run():
        with torch.no_grad():
            render(s, cam, backend=backend)
    return run


def _forward_backward(s, cam, backend, phases=None):
    leaves = _leaves(s)
    tau = torch.zeros(6, requires_grad=True)

    def run():
        t0 = time.perf_counter()
        out = render(leaves, cam, tau=tau, backend=backend)
        fwd = build.get().phase_ms()[:3] if phases is not None else None
        (out.color.sum() + out.depth.sum() + out.normal.sum() + out.opacity.sum()).backward()
        if phases is not None:  # the kernel's phases of this run, then its glue
            split = fwd + build.get().phase_ms()[3:]
            phases.append(split + [(time.perf_counter() - t0) * 1e3 - sum(split)])
    return run


def box_pairs(s: Splats, cam: Camera) -> int:
    with torch.no_grad():
        p = project(s, cam, cam.world_to_camera)
        b = p.box[p.visible]
        return int(((b[:, 1] - b[:, 0] + 1) * (b[:, 3] - b[:, 2] + 1)).sum())


def _direct(ext, s: Splats, cam: Camera, grads):
    """One forward + backward of ``ext`` called directly: [phase ms..., total ms] and every output."""
    args = (float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy), int(cam.width), int(cam.height))
    view, none = cam.world_to_camera.to(torch.float32), torch.empty(0, dtype=torch.float64)
    t0 = time.perf_counter()
    color, depth, normal, opacity, contribution, visible, *state = ext.forward(
        s.means, s.quats, s.scales, s.colors, s.opacities, view, *args, *_CONSTANTS, none, -1)
    fwd = ext.phase_ms()[:3]
    back = ext.backward(s.means, s.quats, s.scales, view, *args, *_CONSTANTS, *state, opacity, depth, *grads,
                        True, True, none, -1)
    total = (time.perf_counter() - t0) * 1e3
    return fwd + ext.phase_ms()[3:] + [total], [color, depth, normal, opacity, contribution, visible, *back]


def _same_bytes(a: list, b: list) -> bool:
    def raw(t):
        return t.contiguous().view(torch.uint8) if t.dtype != torch.bool else t
    return len(a) == len(b) and all(x.shape == y.shape and torch.equal(raw(x), raw(y)) for x, y in zip(a, b))


def compare(rev: str, resolutions: list[str], counts: list[int], pairs: int) -> None:
    """This checkout's kernel (A) against revision ``rev``'s (B), alternating, paired ratios B / A."""
    root = Path(__file__).resolve().parents[1]
    try:
        text = subprocess.run(["git", "show", f"{rev}:slam/render/csrc/render.cpp"], cwd=root, check=True,
                              capture_output=True, text=True).stdout
    except subprocess.CalledProcessError as exc:
        raise SystemExit(f"--against {rev}: {exc.stderr.strip()}") from None
    one_build = build.module_name(text) == build.module_name()  # the same source: the same build
    exts = {"this checkout": build.get(), rev: build.get() if one_build else build.build(text=text)}
    print(f"A = this checkout, B = {rev}; threads {torch.get_num_threads()}, kernel {build.get().simd()} "
          f"{build.get().arith()}, load average {os.getloadavg()[0]:.2f}")
    head = ["res", "N", "phase", "A median (min)", "B median (min)", "B / A paired median"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for res in resolutions:
        w, h = (int(v) for v in res.split("x"))
        for n in counts:
            s, cam = room_scene(n), room_camera(w, h)
            g = torch.Generator().manual_seed(0)
            grads = [torch.rand(h, w, 3, generator=g) - 0.5, torch.rand(h, w, generator=g) - 0.5,
                     torch.rand(h, w, 3, generator=g) - 0.5, torch.rand(h, w, generator=g) - 0.5]
            runs = {name: [] for name in exts}
            outs = {name: _direct(ext, s, cam, grads)[1] for name, ext in exts.items()}  # also the warm-up
            names = list(exts)
            for i in range(pairs):
                for name in (names if i % 2 == 0 else names[::-1]):
                    runs[name].append(_direct(exts[name], s, cam, grads)[0])
            a, b = runs[names[0]], runs[names[1]]
            for i, phase in enumerate(list(PHASES) + ["total"]):
                xa, xb = [r[i] for r in a], [r[i] for r in b]
                ratio = statistics.median(y / x for x, y in zip(xa, xb))
                print(f"| {res} | {n} | {phase} | {statistics.median(xa):.2f} ({min(xa):.2f}) | "
                      f"{statistics.median(xb):.2f} ({min(xb):.2f}) | {ratio:.3f} |")
            same = _same_bytes(outs[names[0]], outs[names[1]])
            print(f"| {res} | {n} | outputs and gradients | {'the same bytes' if same else 'differ'} | | |", flush=True)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", nargs="*", default=["160x120", "320x240", "640x480"])
    ap.add_argument("--n", nargs="*", type=int, default=[5000, 20000, 50000])
    ap.add_argument("--repeats", type=int, default=9, help="timed runs of the kernel (reference: a third)")
    ap.add_argument("--max-reference-pairs", type=float, default=1.5e6,
                    help="skip the reference above this many box pairs (it needs ~3 KB of memory per pair)")
    ap.add_argument("--against", metavar="REV", help="time this checkout's kernel against git revision REV's")
    ap.add_argument("--pairs", type=int, default=40, help="alternating pairs of calls per row with --against")
    args = ap.parse_args()
    if build.get() is None:
        raise SystemExit("the compiled renderer could not be built; nothing to compare")
    if args.against:
        return compare(args.against, args.res, args.n, args.pairs)
    print(f"threads {torch.get_num_threads()}, kernel {build.get().simd()} {build.get().arith()} (GSLOG_PROFILE), "
          f"load average {os.getloadavg()[0]:.2f}")
    head = ["res", "N", "pairs", "ref fwd", "ref f+b", "cpu fwd", "cpu f+b", "speed-up"] + list(PHASES) + ["glue"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for res in args.res:
        w, h = (int(v) for v in res.split("x"))
        for n in args.n:
            s, cam = room_scene(n), room_camera(w, h)
            pairs = box_pairs(s, cam)
            phases: list[list[float]] = []
            cpu_f = _time(_forward(s, cam, "cpu"), args.repeats)
            cpu_fb = _time(_forward_backward(s, cam, "cpu", phases), args.repeats)
            split = [min(p[i] for p in phases[1:]) for i in range(len(PHASES) + 1)]
            if pairs <= args.max_reference_pairs:
                r = max(1, args.repeats // 3)
                ref_f = _time(_forward(s, cam, "reference"), r)[0]
                ref_fb = _time(_forward_backward(s, cam, "reference"), r)[0]
                ref_cells = [f"{ref_f:.1f}", f"{ref_fb:.1f}", f"{ref_fb / cpu_fb[0]:.0f}×"]
            else:
                ref_cells = ["—", "—", "—"]
            row = [res, str(n), f"{pairs / 1e6:.2f}M", *ref_cells[:2], f"{cpu_f[0]:.2f} ({cpu_f[1]:.2f})",
                   f"{cpu_fb[0]:.2f} ({cpu_fb[1]:.2f})", ref_cells[2]]
            row += [f"{v:.2f}" for v in split]
            print("| " + " | ".join(row) + " |", flush=True)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
