#!/usr/bin/env python3
"""RAMDepth in PyTorch, written from docs/model.md alone: the yardstick
for our speed figures on the same machine (BENCHMARKS.md, "Network speed").

    python tools/pytorch_reference.py parity FIXTURE   # same network as the fixture?
    python tools/pytorch_reference.py bench [--channels-last]

`parity` loads the fixture's tiny weights and inputs and compares the
upsampled depth of every iteration and the scores with the fixture (which an
independent PyTorch implementation wrote), so the timings below are of the
network the contract describes. `bench` times the paper config as `ramdepth bench`
does: inference with 4 sources and 40 iterations at 384x512 and 576x768
(only the last iteration upsampled), and one training step at 256x320
(forward with every iteration upsampled, the gamma-weighted L1 sequence loss,
backward, global-norm clipping, AdamW), each after a warm-up, with the peak
resident set (VmHWM, reset before each measurement).

Needs torch (CPU) and, for `parity`, safetensors. Not part of the build or
the tests.
"""
import argparse
import math
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

SCALE = 8


def conv(cin, cout, k, stride=1):
    if isinstance(k, int):
        k = (k, k)
    return nn.Conv2d(cin, cout, k, stride=stride, padding=(k[0] // 2, k[1] // 2))


class ConvBn(nn.Module):
    def __init__(self, cin, cout, k, stride):
        super().__init__()
        self.conv = conv(cin, cout, k, stride)
        self.bn = nn.BatchNorm2d(cout, eps=1e-5, momentum=0.1)

    def forward(self, x):
        return self.bn(self.conv(x))


class Block(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1, self.bn1 = conv(cin, cout, 3, stride), nn.BatchNorm2d(cout)
        self.conv2, self.bn2 = conv(cout, cout, 3), nn.BatchNorm2d(cout)
        self.downsample = ConvBn(cin, cout, 1, stride) if stride != 1 or cin != cout else None

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return F.relu(x + y)


class Encoder(nn.Module):
    def __init__(self, cfg, out_dim):
        super().__init__()
        self.stem = ConvBn(3, cfg["stem"], 7, 2)
        cin, stages = cfg["stem"], []
        for cout, stride in zip(cfg["stages"], [1, 2, 2, 1]):
            stages.append(nn.ModuleList([Block(cin, cout, stride), Block(cout, cout, 1)]))
            cin = cout
        self.stages = nn.ModuleList(stages)
        self.out = conv(cin, out_dim, 1)

    def forward(self, x):
        x = F.relu(self.stem(x))
        for stage in self.stages:
            for block in stage:
                x = block(x)
        return self.out(x)


class ConvGru(nn.Module):
    def __init__(self, hidden, inputs, k):
        super().__init__()
        self.convz, self.convr, self.convq = (conv(hidden + inputs, hidden, k) for _ in range(3))

    def forward(self, h, x):
        hx = torch.cat([h, x], 1)
        z, r = torch.sigmoid(self.convz(hx)), torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, x], 1)))
        return (1 - z) * h + z * q


class Update(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        c0, c1 = cfg["corr"]
        d0, d1 = cfg["depth"]
        z = (2 * cfg["radius"] + 1) ** 2
        self.corr0, self.corr1 = conv(z, c0, 1), conv(c0, c1, 3)
        self.depth0, self.depth1 = conv(1, d0, 7), conv(d0, d1, 3)
        self.motion = conv(c1 + d1, cfg["motion"] - 1, 3)
        gru_in = cfg["context"] + cfg["motion"]
        self.gru_h = ConvGru(cfg["hidden"], gru_in, (1, 5))
        self.gru_v = ConvGru(cfg["hidden"], gru_in, (5, 1))
        self.head0, self.head1 = conv(cfg["hidden"], cfg["head"], 3), conv(cfg["head"], 1, 3)

    def forward(self, h, context, corr, depth):
        c = F.relu(self.corr1(F.relu(self.corr0(corr))))
        d = F.relu(self.depth1(F.relu(self.depth0(depth))))
        m = torch.cat([F.relu(self.motion(torch.cat([c, d], 1))), depth], 1)
        x = torch.cat([context, m], 1)
        h = self.gru_v(self.gru_h(h, x), x)
        return h, self.head1(F.relu(self.head0(h)))


class Offsets(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        z = (2 * cfg["radius"] + 1) ** 2
        self.conv = ConvBn(cfg["context"] + cfg["hidden"] + 1, cfg["offset"], 3, 1)
        self.out = conv(cfg["offset"], 2 * z, 1)

    def forward(self, context, hidden, depth):
        return self.out(F.relu(self.conv(torch.cat([context, hidden, depth], 1))))


class Upsample(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        cin = cfg["hidden"] + cfg["hidden"] + cfg["context"]
        self.conv0, self.conv1 = conv(cin, cfg["upsample"], 3), conv(cfg["upsample"], 9 * SCALE * SCALE, 1)

    def forward(self, depth, hidden, reference):
        b, _, h, w = depth.shape
        mask = 0.25 * self.conv1(F.relu(self.conv0(torch.cat([hidden, reference], 1))))
        mask = torch.softmax(mask.view(b, 9, SCALE, SCALE, h, w), 1)
        neighbours = F.unfold(depth, 3, padding=1).view(b, 9, 1, 1, h, w)
        up = (mask * neighbours).sum(1)  # [B, a, b, y, x]
        return up.permute(0, 3, 1, 4, 2).reshape(b, 1, h * SCALE, w * SCALE)


PAPER = dict(stem=64, stages=[64, 96, 128, 128], feature=256, hidden=128, context=128, offset=256,
             corr=[256, 192], depth=[128, 64], motion=128, head=64, upsample=384, radius=4)
TINY = dict(stem=8, stages=[8, 12, 16, 16], feature=16, hidden=16, context=16, offset=32,
            corr=[32, 24], depth=[16, 8], motion=16, head=8, upsample=48, radius=4)


class RamDepth(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.feature_encoder = Encoder(cfg, cfg["feature"])
        self.reference_encoder = Encoder(cfg, cfg["hidden"] + cfg["context"])
        self.offsets = Offsets(cfg)
        self.update = Update(cfg)
        self.upsample = Upsample(cfg)

    def forward(self, reference, sources, intrinsics, poses, iterations, every_iteration):
        cfg, r = self.cfg, self.cfg["radius"]
        b, n, _, hi, wi = sources.shape
        features = self.feature_encoder(torch.cat([reference, sources.flatten(0, 1)], 0))
        f = features.shape[1]
        f0, fs = features[:b], features[b:].view(b, n, *features.shape[1:])
        _, _, h, w = f0.shape
        # C_i[p, q] as B·h·w one-channel h×w images, for grid_sample.
        volumes = [torch.einsum("bfp,bfq->bpq", f0.flatten(2), fs[:, i].flatten(2)).div(math.sqrt(f)).reshape(b * h * w, 1, h, w)
                   for i in range(n)]
        ref_out = self.reference_encoder(reference)
        hidden, context = torch.tanh(ref_out[:, :cfg["hidden"]]), F.relu(ref_out[:, cfg["hidden"]:])

        k = intrinsics.clone()
        k[:, :, :2] /= SCALE
        ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
        pixels = torch.stack([xs, ys, torch.ones_like(xs)]).view(1, 3, h * w)
        rays = torch.linalg.inv(k[:, 0]) @ pixels  # [B, 3, hw]
        side = 2 * r + 1
        iy, ix = torch.meshgrid(torch.arange(side, dtype=torch.float32) - r, torch.arange(side, dtype=torch.float32) - r, indexing="ij")
        window = torch.stack([ix.flatten(), iy.flatten()], -1)  # [Z, 2], z = 9·iy + ix

        depth = torch.zeros(b, 1, h, w)
        depths, scores = [], [None] * n
        for s in range(iterations):
            i = s % n
            depth = depth.detach()
            y = poses[:, i, :3, :3] @ (depth.view(b, 1, h * w) * rays) + poses[:, i, :3, 3:]
            p = k[:, i + 1] @ y
            valid = y[:, 2:3] > 1e-6
            uv = torch.where(valid, p[:, :2] / torch.where(valid, y[:, 2:3], torch.ones_like(y[:, 2:3])), torch.full_like(p[:, :2], -1e4))
            uv = uv.permute(0, 2, 1).reshape(b * h * w, 1, 1, 2)
            theta = self.offsets(context, hidden, depth)  # [B, 2Z, h, w]
            theta = theta.view(b, -1, 2, h * w).permute(0, 3, 1, 2).reshape(b * h * w, 1, -1, 2)
            at = uv + window.view(1, 1, -1, 2) + theta
            grid = torch.stack([2 * at[..., 0] / (w - 1) - 1, 2 * at[..., 1] / (h - 1) - 1], -1)
            corr = F.grid_sample(volumes[i], grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            corr = corr.view(b, h, w, -1).permute(0, 3, 1, 2)
            scores[i] = corr.detach().mean((1, 2, 3))
            hidden, delta = self.update(hidden, context, corr, depth)
            depth = depth + delta
            if every_iteration or s + 1 == iterations:
                depths.append(self.upsample(depth, hidden, ref_out))
        return depths, torch.stack(scores, 1)


def sequence_loss(depths, gt, gamma=0.8):
    valid = torch.isfinite(gt) & (gt > 0)
    s = len(depths)
    return sum(gamma ** (s - 1 - i) * (gt - d).abs()[valid].mean() for i, d in enumerate(depths))


def parity(path):
    from safetensors.torch import load_file
    t = load_file(path)
    model = RamDepth(TINY)
    weights = {k[len("weights."):]: v for k, v in t.items() if k.startswith("weights.")}
    missing, unexpected = model.load_state_dict(weights, strict=False)
    assert not unexpected and all(m.endswith("num_batches_tracked") for m in missing), (missing, unexpected)
    model.eval()
    iters = int(t["input.iters"].item())
    with torch.no_grad():
        depths, scores = model(t["input.reference"], t["input.sources"], t["input.intrinsics"], t["input.poses"], iters, True)
    worst = 0.0
    for s, d in enumerate(depths):
        e = ((d - t[f"eval.depth.{s}"]).abs() / t[f"eval.depth.{s}"].abs().clamp_min(1)).max().item()
        worst = max(worst, e)
    e = (scores - t["eval.scores"]).abs().max().item()
    print(f"parity with the fixture: depth error {worst:.2e}, scores error {e:.2e} (1e-4 required)")
    return worst < 1e-4 and e < 1e-4


def reset_peak():
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def peak_gib():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM"):
            return int(line.split()[1]) / 2**20


def inputs(h, w, n=4, b=1):
    g = torch.Generator().manual_seed(0)
    k = torch.tensor([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1]]).expand(b, n + 1, 3, 3).clone()
    poses = torch.eye(4).expand(b, n, 4, 4).clone()
    for i in range(n):
        poses[:, i, 0, 3] = 0.1 * (i + 1)
    return (torch.randn(b, 3, h, w, generator=g), torch.randn(b, n, 3, h, w, generator=g), k, poses)


def bench(channels_last, repeats, inference=True):
    torch.manual_seed(0)
    model = RamDepth(PAPER)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    model = model.to(memory_format=fmt)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, oneDNN {torch.backends.mkldnn.is_available()},"
          f" {'channels-last' if channels_last else 'NCHW'}; median of {repeats} after a warm-up")
    print("| measurement | time | peak RSS |\n|---|---|---|")
    model.eval()
    for h, w in [(384, 512), (576, 768)] if inference else []:
        x = inputs(h, w)
        x = (x[0].to(memory_format=fmt), x[1], x[2], x[3])
        times = []
        with torch.inference_mode():
            model(*x, 40, False)
            reset_peak()
            for _ in range(repeats):
                t0 = time.perf_counter()
                model(*x, 40, False)
                times.append(time.perf_counter() - t0)
        print(f"| inference {h}x{w}, 4 sources, 40 iterations | {sorted(times)[len(times) // 2]:.2f} s | {peak_gib():.2f} GiB |", flush=True)
    model.train()
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-5)
    x = inputs(256, 320)
    gt = torch.rand(1, 1, 256, 320) * 5 + 1

    def step():
        optimiser.zero_grad(set_to_none=True)
        depths, _ = model(*x, 40, True)
        loss = sequence_loss(depths, gt)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()

    step()
    reset_peak()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    print(f"| training step 256x320, 4 sources, 40 iterations | {sorted(times)[len(times) // 2]:.2f} s | {peak_gib():.2f} GiB |")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["parity", "bench"])
    ap.add_argument("fixture", nargs="?")
    ap.add_argument("--channels-last", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--train-only", action="store_true", help="time the training step only (as `ramdepth bench --inference none`)")
    a = ap.parse_args()
    torch.set_num_threads(2)
    if a.what == "parity":
        sys.exit(0 if parity(a.fixture) else 1)
    bench(a.channels_last, a.repeats, inference=not a.train_only)
