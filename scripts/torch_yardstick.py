#!/usr/bin/env python3
"""PyTorch reference for `ssv-train bench`: the same viewpoint network V, timed the same way.

The issue-3 yardstick was measured in PyTorch on a V of another size; per-GMAC speed depends on
the layer shapes, so this script builds *our* V and S (`ssv-core/src/vpnet.rs`, `synthesis.rs`; the `small`,
`mini` and `paper` presets) in PyTorch and times the bench's parts, so that both can be measured side by side on
the same machine in the same minutes:

- `v_forward_backward`: V forward on the real batch, style MSE + viewpoint heads + mean score,
  backward, Adam;
- `gradient_penalty`: V forward on the interpolates, `autograd.grad(create_graph=True)`, the
  penalty, its backward (the double backward), Adam;
- `s_forward_backward`: the synthesis network S (`ssv-core/src/synthesis.rs`) forward on random
  rotations and styles, a mean-square loss, backward, Adam (mapping network at 0.01x lr).

Usage: python3 scripts/torch_yardstick.py [--preset small] [--batch-size 8] [--repeats 5]
[--threads 2] [--json] [--layers]. `--layers` instead times the forward, input gradient and
weight gradient of each of the `small` S's 3D convolutions at batch 8 on their own, as
`cargo bench -p ssv-core --bench layers3d -- s-layers` does for ours. Needs `torch` (not a dependency of the project; only for this
comparison). Written from our own architecture, not from any released SSV code.
"""

import argparse
import json
import math
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

PRESETS = {
    # resolution, stem, blocks, final, head, style_dim (ssv-core/src/config.rs)
    "small": (64, 32, [32, 64, 128, 256], 256, 128, 64),
    "mini": (32, 16, [32, 64, 128], 128, 64, 32),
    "paper": (128, 128, [256, 512, 512, 512, 512], 512, 256, 128),
}
S_PRESETS = {
    # style_half, mapping_layers, blocks3d, post_rotation, projection, blocks2d
    "small": (32, 4, [128, 64, 32], [32, 32, 16, 16], 256, [128, 64, 32]),
    "mini": (16, 4, [64, 32], [32, 16], 128, [64, 32, 16]),
    "paper": (64, 8, [512, 512, 256], [128, 128, 64, 64], 1024, [512, 512, 256, 128]),
}


class EqualConv2d(nn.Module):
    """Equalized learning rate: N(0, 1) weights scaled by 1/sqrt(fan_in) at run time."""

    def __init__(self, cin, cout, k, pad):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(cout, cin, k, k))
        self.bias = nn.Parameter(torch.zeros(cout))
        self.scale = math.sqrt(2.0 / (cin * k * k))
        self.pad = pad

    def forward(self, x):
        return F.conv2d(x, self.weight * self.scale, self.bias, padding=self.pad)


class EqualLinear(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(cout, cin))
        self.bias = nn.Parameter(torch.zeros(cout))
        self.scale = math.sqrt(2.0 / cin)

    def forward(self, x):
        return F.linear(x, self.weight * self.scale, self.bias)


def norm_act(x):
    return F.leaky_relu(F.instance_norm(x, eps=1e-5), 0.2)


def minibatch_stddev(x):
    std = (x.var(0, unbiased=False) + 1e-8).sqrt().mean()
    b, _, h, w = x.shape
    return torch.cat([x, std.reshape(1, 1, 1, 1).expand(b, 1, h, w)], 1)


class AngleNet(nn.Module):
    def __init__(self, f, hidden):
        super().__init__()
        self.fc = EqualLinear(f, hidden)
        self.log_ccss = EqualLinear(hidden, 2)
        self.sign = EqualLinear(hidden, 4)

    def forward(self, x):
        h = F.relu(self.fc(x))
        return F.log_softmax(self.log_ccss(h), -1), self.sign(h)


class ViewpointNet(nn.Module):
    def __init__(self, preset):
        super().__init__()
        _, stem, blocks, f, head, style_dim = PRESETS[preset]
        self.stem = EqualConv2d(3, stem, 1, 0)
        self.blocks = nn.ModuleList()
        cin = stem
        for c in blocks:
            self.blocks.append(nn.ModuleList([EqualConv2d(cin, c, 3, 1), EqualConv2d(c, c, 3, 1)]))
            cin = c
        self.final1 = EqualConv2d(cin + 1, f, 3, 1)
        self.final2 = EqualConv2d(f, f, 4, 0)
        self.score = EqualLinear(f, 1)
        self.style = EqualLinear(f, style_dim)
        self.angles = nn.ModuleList([AngleNet(f, head) for _ in range(3)])

    def forward(self, x):
        x = self.stem(x)
        for c1, c2 in self.blocks:
            x = F.avg_pool2d(norm_act(c2(norm_act(c1(x)))), 2)
        x = norm_act(self.final1(minibatch_stddev(x)))
        x = F.leaky_relu(self.final2(x), 0.2).flatten(1)
        return self.score(x).squeeze(1), self.style(x), [a(x) for a in self.angles]


class EqualConv3d(EqualConv2d):
    def __init__(self, cin, cout):
        super().__init__(cin, cout, 3, 1)
        self.weight = nn.Parameter(torch.randn(cout, cin, 3, 3, 3))
        self.scale = math.sqrt(2.0 / (cin * 27))

    def forward(self, x):
        return F.conv3d(x, self.weight * self.scale, self.bias, padding=1)


class AdaIn(nn.Module):
    def __init__(self, c, style_dim):
        super().__init__()
        self.style = EqualLinear(style_dim, 2 * c)
        self.style.bias.data[:c] = 1.0

    def forward(self, x, w):
        gamma, beta = self.style(w).chunk(2, 1)
        shape = (x.shape[0], -1) + (1,) * (x.dim() - 2)
        x = F.instance_norm(x, eps=1e-5)
        return F.leaky_relu(x * gamma.reshape(shape) + beta.reshape(shape), 0.2)


class StyledBlock(nn.Module):
    def __init__(self, cin, c, style_dim, conv):
        super().__init__()
        self.conv1 = conv(cin, c) if cin else None
        self.adain1 = AdaIn(c, style_dim)
        self.conv2 = conv(c, c)
        self.adain2 = AdaIn(c, style_dim)

    def forward(self, x, w):
        x = self.conv1(x) if self.conv1 is not None else x
        return self.adain2(self.conv2(self.adain1(x, w)), w)


class SynthesisNet(nn.Module):
    def __init__(self, preset):
        super().__init__()
        half, depth, b3, post, proj, b2 = S_PRESETS[preset]
        self.half = half
        self.mapping = nn.ModuleList([EqualLinear(half, half) for _ in range(depth)])
        self.constant = nn.Parameter(torch.randn(1, b3[0], 4, 4, 4))
        self.blocks3d = nn.ModuleList(
            StyledBlock(b3[i - 1] if i else None, c, half, EqualConv3d) for i, c in enumerate(b3)
        )
        chans = [b3[-1]] + post
        self.post = nn.ModuleList(EqualConv3d(chans[i], chans[i + 1]) for i in range(len(post)))
        vol = 4 << (len(b3) - 1)
        self.projection = EqualConv2d(post[-1] * vol, proj, 1, 0)
        self.slope = nn.Parameter(torch.full((proj,), 0.25))
        chans = [proj] + b2
        self.blocks2d = nn.ModuleList(
            StyledBlock(chans[i], chans[i + 1], half, lambda a, b: EqualConv2d(a, b, 3, 1))
            for i in range(len(b2))
        )
        self.to_rgb = EqualConv2d(b2[-1], 3, 1, 0)

    def map(self, z):
        z = z * (z.square().mean(1, keepdim=True) + 1e-8).rsqrt()
        for layer in self.mapping:
            z = F.leaky_relu(layer(z), 0.2)
        return z

    def forward(self, rotation, style):
        b = style.shape[0]
        w3, w2 = self.map(style[:, : self.half]), self.map(style[:, self.half :])
        x = self.constant.expand(b, -1, -1, -1, -1)
        for i, block in enumerate(self.blocks3d):
            if i:
                x = F.interpolate(x, scale_factor=2, mode="trilinear", align_corners=False)
            x = block(x, w3)
        theta = torch.cat([rotation, torch.zeros(b, 3, 1)], 2)
        grid = F.affine_grid(theta, list(x.shape), align_corners=False)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        for conv in self.post:
            x = F.leaky_relu(conv(x), 0.2)
        _, c, d, h, w = x.shape
        x = F.prelu(self.projection(x.reshape(b, c * d, h, w)), self.slope)
        for i, block in enumerate(self.blocks2d):
            if i:
                x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
            x = block(x, w2)
        return self.to_rgb(x)


def s_macs_per_image(preset):
    half, depth, b3, post, proj, b2 = S_PRESETS[preset]
    adain = lambda c: 2 * 2 * c * half
    macs, cin = 2 * depth * half * half, None
    for i, c in enumerate(b3):
        vox = (4 << i) ** 3
        macs += (vox * 27 * cin * c if cin else 0) + vox * 27 * c * c + adain(c)
        cin = c
    vol = 4 << (len(b3) - 1)
    for o in post:
        macs += vol**3 * 27 * cin * o
        cin = o
    macs += vol * vol * cin * vol * proj
    cin = proj
    for i, o in enumerate(b2):
        side = vol << i
        macs += side * side * 9 * (cin * o + o * o) + adain(o)
        cin = o
    return macs + (vol << (len(b2) - 1)) ** 2 * cin * 3


def macs_per_image(preset):
    r, stem, blocks, f, _, _ = PRESETS[preset]
    macs, cin, hw = 3 * stem * r * r, stem, r
    for c in blocks:
        macs += (cin * c + c * c) * 9 * hw * hw
        cin, hw = c, hw // 2
    return macs + (cin + 1) * f * 9 * hw * hw + f * f * 16


def timed(repeats, f):
    f()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    times.sort()
    return {"median_s": times[len(times) // 2], "min_s": times[0]}


SMALL_S_CONV3D = [(128, 128, 4), (128, 64, 8), (64, 64, 8), (64, 32, 16), (32, 32, 16),
                  (32, 16, 16), (16, 16, 16)]


def layers(batch, repeats):
    print(f"PyTorch {torch.__version__}, small S's conv3d layers, batch {batch}, k 3, pad 1:"
          " ms (GFLOP/s), each part alone")
    print("| Cin->Cout @side | forward | input grad | weight grad |")
    print("|---|---|---|---|")
    for ci, co, n in SMALL_S_CONV3D:
        x, w = torch.randn(batch, ci, n, n, n), torch.randn(co, ci, 3, 3, 3) * 0.05
        flop = 2.0 * batch * ci * co * 27 * n**3
        with torch.no_grad():
            fwd = timed(repeats, lambda: F.conv3d(x, w, padding=1))["median_s"]
        xr, wr = x.clone().requires_grad_(True), w.clone().requires_grad_(True)
        # Only x, or only w, requires grad: the backward computes that one gradient.
        y_dx = F.conv3d(xr, w, padding=1).sum()
        dx = timed(repeats, lambda: y_dx.backward(retain_graph=True))["median_s"]
        y_dw = F.conv3d(x, wr, padding=1).sum()
        dw = timed(repeats, lambda: y_dw.backward(retain_graph=True))["median_s"]
        cell = lambda s: f"{s * 1e3:.2f} ({flop / s / 1e9:.0f})"
        print(f"| {ci}->{co} @{n} | {cell(fwd)} | {cell(dx)} | {cell(dw)} |")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--preset", default="small", choices=sorted(PRESETS))
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", action="store_true")
    p.add_argument("--layers", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    if a.layers:
        layers(a.batch_size, max(a.repeats, 9))
        return
    torch.manual_seed(0)
    r, style_dim, b = PRESETS[a.preset][0], PRESETS[a.preset][5], a.batch_size

    v = ViewpointNet(a.preset)
    opt = torch.optim.Adam(v.parameters(), lr=1e-4, betas=(0.0, 0.99))
    real = torch.rand(b, 3, r, r) * 2 - 1
    fake = torch.rand(b, 3, r, r) * 2 - 1
    style = torch.randn(b, style_dim)
    ccss = torch.softmax(torch.randn(b, 2), -1)
    sign = torch.randint(0, 4, (b,))
    eps = torch.rand(b, 1, 1, 1)

    def v_step():
        score, z, heads = v(real)
        loss = F.mse_loss(z, style) + score.mean()
        for log_ccss, sign_logits in heads:
            loss = loss - (ccss * log_ccss).sum(1).mean() + F.cross_entropy(sign_logits, sign)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def gp_step():
        x_hat = (fake + (real - fake) * eps).requires_grad_(True)
        score = v(x_hat)[0]
        (grad,) = torch.autograd.grad(score.sum(), x_hat, create_graph=True)
        gp = ((grad.square().flatten(1).sum(1) + 1e-8).sqrt() - 1).square().mean()
        opt.zero_grad(set_to_none=True)
        gp.backward()
        opt.step()

    s_net = SynthesisNet(a.preset)
    mapping = [p for n, p in s_net.named_parameters() if n.startswith("mapping.")]
    rest = [p for n, p in s_net.named_parameters() if not n.startswith("mapping.")]
    opt_s = torch.optim.Adam(
        [{"params": rest}, {"params": mapping, "lr": 1e-6}], lr=1e-4, betas=(0.0, 0.99)
    )
    rotation = torch.linalg.qr(torch.randn(b, 3, 3))[0]
    s_style = torch.randn(b, 2 * S_PRESETS[a.preset][0])

    def s_step():
        loss = s_net(rotation, s_style).square().mean()
        opt_s.zero_grad(set_to_none=True)
        loss.backward()
        opt_s.step()

    report = {
        "preset": a.preset,
        "batch_size": b,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "v_gmacs": macs_per_image(a.preset) * 1e-9,
        "v_forward_backward": timed(a.repeats, v_step),
        "gradient_penalty": timed(a.repeats, gp_step),
        "s_gmacs": s_macs_per_image(a.preset) * 1e-9,
        "s_forward_backward": timed(a.repeats, s_step),
    }
    if a.json:
        print(json.dumps(report))
    else:
        print(f"PyTorch {report['torch']}, {a.threads} threads, preset {a.preset} batch {b}"
              f" (V {report['v_gmacs']:.3f} GMACs per image), median of {a.repeats}")
        for part in ["v_forward_backward", "gradient_penalty", "s_forward_backward"]:
            t = report[part]
            g = report["s_gmacs" if part.startswith("s_") else "v_gmacs"] * b
            print(f"{part:20} {t['median_s']:8.3f} s  min {t['min_s']:.3f}  "
                  f"{t['median_s'] / g:.3f} s per GMAC x batch")


if __name__ == "__main__":
    main()
